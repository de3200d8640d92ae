//! The experiments' CSV files, written and read with the `csv` crate.
//!
//! Writing: rows are serde structs (or tuples of them) whose float fields
//! are [`Fixed`], so every file keeps the decimals it has always had
//! (`{:.2}` and the like, `NaN` for a missing value) whatever serde's own
//! float formatting would do. Reading ([`read`]) is what `metafly
//! experiment replot` and the experiments' own figures draw from, so a
//! figure is always a function of the CSV beside it. Every error names the
//! file.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Serialize, Serializer};

/// A CSV file that could not be written or read; `message` says why and
/// where (the csv crate gives the line of a malformed record).
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct CsvError {
    /// The file.
    pub path: String,
    /// What went wrong.
    pub message: String,
}

impl CsvError {
    fn new(path: &Path, message: impl std::fmt::Display) -> Self {
        CsvError {
            path: path.display().to_string(),
            message: message.to_string(),
        }
    }
}

/// A float written with exactly `P` decimals (`format!("{:.P}")`): `NaN`,
/// `inf` and `-inf` as Rust prints them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fixed<const P: usize>(pub f64);

impl<const P: usize> Serialize for Fixed<P> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&format_args!("{:.*}", P, self.0))
    }
}

/// Writes `rows` to `path` under the header `header` (field names of the
/// rows are not used: the header is the file's contract, spelled out where
/// the file is made).
pub fn write<R: Serialize>(
    path: &Path,
    header: &[&str],
    rows: impl IntoIterator<Item = R>,
) -> Result<PathBuf, CsvError> {
    let mut w = csv::WriterBuilder::new()
        .has_headers(false)
        .from_path(path)
        .map_err(|e| CsvError::new(path, e))?;
    w.write_record(header).map_err(|e| CsvError::new(path, e))?;
    for r in rows {
        w.serialize(r).map_err(|e| CsvError::new(path, e))?;
    }
    w.flush().map_err(|e| CsvError::new(path, e))?;
    Ok(path.to_path_buf())
}

/// The records of `path` (after its header), each deserialised by column
/// position into `R`, and the header itself. A header other than `want`
/// (when given) is an error, so a figure never draws from the wrong file.
pub fn read<R: DeserializeOwned>(
    path: &Path,
    want: Option<&[&str]>,
) -> Result<(Vec<String>, Vec<R>), CsvError> {
    let mut r = csv::ReaderBuilder::new()
        .has_headers(false)
        .from_path(path)
        .map_err(|e| CsvError::new(path, e))?;
    let mut records = r.records();
    let header: Vec<String> = match records.next() {
        Some(h) => h
            .map_err(|e| CsvError::new(path, e))?
            .iter()
            .map(String::from)
            .collect(),
        None => return Err(CsvError::new(path, "empty file (no header)")),
    };
    if let Some(w) = want {
        if header != w {
            return Err(CsvError::new(
                path,
                format!(
                    "expected the header {:?}, found {:?}",
                    w.join(","),
                    header.join(",")
                ),
            ));
        }
    }
    let mut rows = Vec::new();
    for rec in records {
        let rec = rec.map_err(|e| CsvError::new(path, e))?;
        let line = rec.position().map_or(0, |p| p.line());
        rows.push(
            rec.deserialize(None)
                .map_err(|e| CsvError::new(path, format!("line {line}: {e}")))?,
        );
    }
    Ok((header, rows))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_floats_keep_their_decimals_and_nan() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.csv");
        let rows = vec![
            (
                "action noise σ = 0",
                3u64,
                Fixed::<2>(1.005),
                Fixed::<0>(200000.0),
            ),
            ("x", 0, Fixed(f64::NAN), Fixed(-0.4)),
        ];
        write(&p, &["label", "seed", "v", "w"], rows).unwrap();
        assert_eq!(
            std::fs::read_to_string(&p).unwrap(),
            format!(
                "label,seed,v,w\naction noise σ = 0,3,{:.2},200000\nx,0,NaN,-0\n",
                1.005
            )
        );
        let (h, back): (_, Vec<(String, u64, f64, f64)>) =
            read(&p, Some(&["label", "seed", "v", "w"])).unwrap();
        assert_eq!(h, ["label", "seed", "v", "w"]);
        assert_eq!(back.len(), 2);
        assert!(back[1].2.is_nan());
    }

    #[test]
    fn a_missing_or_malformed_file_names_itself() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.csv");
        let e = read::<(String,)>(&missing, None).unwrap_err();
        assert!(e.to_string().contains("missing.csv"), "{e}");
        let bad = dir.path().join("bad.csv");
        std::fs::write(&bad, "a,b\n1,x\n").unwrap();
        let e = read::<(u64, f64)>(&bad, Some(&["a", "b"])).unwrap_err();
        assert!(e.to_string().contains("bad.csv"), "{e}");
        assert!(e.to_string().contains("line 2"), "{e}");
        let e = read::<(u64, f64)>(&bad, Some(&["a", "c"])).unwrap_err();
        assert!(e.to_string().contains("expected the header"), "{e}");
        let empty = dir.path().join("empty.csv");
        std::fs::write(&empty, "").unwrap();
        assert!(read::<(u64,)>(&empty, None)
            .unwrap_err()
            .to_string()
            .contains("empty"));
    }
}
