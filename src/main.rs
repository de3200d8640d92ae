//! The `metafly` binary: parses arguments into validated configuration and
//! runs the command. `anyhow` lives only here and in `cli`.

mod cli;

fn main() -> std::process::ExitCode {
    cli::main()
}
