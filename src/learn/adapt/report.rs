//! What a finished adaptation session reports, online or offline: the
//! evaluation table's rows, the status lines of inner steps and of the
//! identified vehicle, and the `--json` summary of `metafly adapt`. Built
//! here so both drivers print the same thing; the binary only prints.

use serde::Serialize;

use crate::learn::eval::EvalSummary;
use crate::mav::LinkStats;

use super::{Choice, Finished, InnerStepReport};

/// States per second of flight (the contract's 60 Hz).
pub const RATE_HZ: f64 = 60.0;

/// One policy's line of the evaluation table.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    /// `original` or `adapted`.
    pub policy: &'static str,
    /// Mean episode return.
    pub mean_return: f64,
    /// Fraction of flights that arrived.
    pub arrival_rate: f64,
    /// Fraction of flights that failed.
    pub failure_rate: f64,
    /// Flights flown.
    pub flights: usize,
    /// Their flight time \[s\].
    pub flight_s: f64,
}

impl Row {
    /// The row of `policy` from its evaluation over `flight_steps` states.
    pub fn new(policy: &'static str, e: &EvalSummary, flight_steps: u64) -> Row {
        Row {
            policy,
            mean_return: e.mean_return,
            arrival_rate: e.arrival_rate,
            failure_rate: e.failure_rate,
            flights: e.episodes,
            flight_s: flight_steps as f64 / RATE_HZ,
        }
    }
}

/// The evaluation rows (original, adapted) and the choice of a session
/// that evaluated; `None` when it ended without its evaluation.
pub fn evaluation(f: &Finished) -> Option<(Vec<Row>, Choice)> {
    let (Some(before), Some(after), Some(kept)) = (&f.original_eval, &f.adapted_eval, f.kept)
    else {
        return None;
    };
    let rows = vec![
        Row::new("original", before, f.eval_steps[0]),
        Row::new("adapted", after, f.eval_steps[1]),
    ];
    Some((rows, kept))
}

/// The table's lines: header, one per row, then the adaptation's totals.
pub fn table(rows: &[Row], f: &Finished) -> Vec<String> {
    let mut lines = vec![format!(
        "{:<10} {:>10} {:>9} {:>9} {:>8} {:>10}",
        "policy", "return", "arrival", "failures", "flights", "flight s"
    )];
    for r in rows {
        lines.push(format!(
            "{:<10} {:>10.1} {:>8.0}% {:>8.0}% {:>8} {:>10.1}",
            r.policy,
            r.mean_return,
            100.0 * r.arrival_rate,
            100.0 * r.failure_rate,
            r.flights,
            r.flight_s
        ));
    }
    lines.push(format!(
        "adaptation: {} inner steps, {:.1} s of flight ({} pairs), compute {:.2} s",
        f.reports.len(),
        f.pairs as f64 / RATE_HZ,
        f.pairs,
        f.compute_s
    ));
    lines
}

/// The identification of a finished session: a status line and its JSON.
pub fn guard_report(f: &Finished) -> (Option<String>, serde_json::Value) {
    match &f.identified {
        None => (None, serde_json::Value::Null),
        Some(Ok(id)) => {
            let d = &id.dynamics;
            let line = format!(
                "vehicle identified from {} steps of the flight: thrust/mass rear {:.3} front {:.3} (nominal 1), wind/mass ({:.1}, {:.1}), motor lag {:.1} ms, residual {:.5}; the adapted file is guarded with it",
                id.samples,
                d.motor_gain[0] / d.mass_scale,
                d.motor_gain[1] / d.mass_scale,
                d.wind[0] / d.mass_scale,
                d.wind[1] / d.mass_scale,
                1e3 * d.motor_lag_s,
                id.residual
            );
            let v = serde_json::json!({
                "dynamics": d,
                "samples": id.samples,
                "residual": id.residual,
            });
            (Some(line), v)
        }
        Some(Err(e)) => (
            Some(format!("no new guard: {e}")),
            serde_json::json!({ "refused": e.to_string() }),
        ),
    }
}

/// The status line of one inner step.
pub fn step_line(r: &InnerStepReport) -> String {
    format!(
        "step {}: {} pairs in {} segments ({} terminal), D loss {:.3}, GAIL reward {:.3}, KL {:.4}, BC {:.4}{}, {:.2} s",
        r.step,
        r.samples,
        r.segments,
        r.terminal_segments,
        r.disc_loss,
        r.mean_gail_reward,
        r.approx_kl,
        r.bc_loss,
        if r.rolled_back {
            format!(
                ", ROLLED BACK ({})",
                r.rollback_reason.as_deref().unwrap_or("?")
            )
        } else {
            String::new()
        },
        r.compute_s
    )
}

/// The `--json` summary of `metafly adapt`.
#[derive(Serialize)]
pub struct Summary<'a> {
    /// `offline` or `mavlink`.
    pub mode: &'a str,
    /// The input policy file.
    pub policy: String,
    /// The demonstrations file.
    pub demos: String,
    /// Its pairs.
    pub demo_pairs: usize,
    /// Where the kept policy was written.
    pub out: Option<String>,
    /// Which policy was kept.
    pub kept: Option<Choice>,
    /// One report per inner step.
    pub inner_steps: &'a [InnerStepReport],
    /// Flight collected for learning \[s\].
    pub adaptation_flight_s: f64,
    /// Transitions collected for learning.
    pub adaptation_pairs: u64,
    /// Segments they came in.
    pub segments: usize,
    /// Setup and inner-step computation \[s\].
    pub compute_s: f64,
    /// The evaluation table.
    pub evaluation: &'a [Row],
    /// How the session stopped (`done`).
    pub stopped: &'a str,
    /// Safety-envelope hand-backs during the session.
    pub envelope_trips: u64,
    /// Link counters, over MAVLink.
    pub link: Option<LinkStats>,
    /// The vehicle model identified from the flight (the adapted file's
    /// guard), why there is none, or null without identification.
    pub guard: serde_json::Value,
}

impl<'a> Summary<'a> {
    /// The summary of a finished session `f` evaluated as `rows` with the
    /// choice `kept`; `demo_pairs` counts the demonstrations file's pairs.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        mode: &'a str,
        policy: String,
        demos: String,
        demo_pairs: usize,
        out: String,
        f: &'a Finished,
        (rows, kept): (&'a [Row], Choice),
        envelope_trips: u64,
        link: Option<LinkStats>,
    ) -> Summary<'a> {
        Summary {
            mode,
            policy,
            demos,
            demo_pairs,
            out: Some(out),
            kept: Some(kept),
            inner_steps: &f.reports,
            adaptation_flight_s: f.pairs as f64 / RATE_HZ,
            adaptation_pairs: f.pairs,
            segments: f.segments,
            compute_s: f.compute_s,
            evaluation: rows,
            stopped: "done",
            envelope_trips,
            link,
            guard: guard_report(f).1,
        }
    }
}
