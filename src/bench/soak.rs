//! The soak's measurements (`metafly demo --soak`), sans-IO: setpoint
//! jitter in a constant-memory histogram, per-window counters, and the
//! window clock. The caller feeds the companion's events with the time it
//! saw them and the vehicle's running totals; nothing here reads a clock.

use std::time::{Duration, Instant};

use crate::companion::Event;

/// The setpoint period at 60 Hz.
pub const PERIOD: Duration = Duration::from_nanos(1_000_000_000 / 60);

/// A histogram of durations in 10 µs bins up to 100 ms (plus one overflow
/// bin): constant memory however long the soak runs.
#[derive(Clone, Debug)]
pub struct Histogram {
    bins: Vec<u64>,
    count: u64,
    max: Duration,
}

const BIN_US: u64 = 10;
const BINS: usize = 10_000;

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            bins: vec![0; BINS + 1],
            count: 0,
            max: Duration::ZERO,
        }
    }
}

impl Histogram {
    /// Adds one sample.
    pub fn add(&mut self, d: Duration) {
        let i = (d.as_micros() as u64 / BIN_US).min(BINS as u64) as usize;
        self.bins[i] += 1;
        self.count += 1;
        self.max = self.max.max(d);
    }

    /// Samples added.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Largest sample.
    pub fn max(&self) -> Duration {
        self.max
    }

    /// Nearest-rank percentile `p` in (0, 100], as the upper edge of its
    /// bin (the exact maximum for the overflow bin); zero when empty.
    pub fn percentile(&self, p: f64) -> Duration {
        if self.count == 0 {
            return Duration::ZERO;
        }
        let rank = ((p / 100.0) * self.count as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (i, &n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return if i == BINS {
                    self.max
                } else {
                    Duration::from_micros((i as u64 + 1) * BIN_US).min(self.max)
                };
            }
        }
        self.max
    }

    /// Adds every sample of `other`.
    pub fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.bins.iter_mut().zip(&other.bins) {
            *a += b;
        }
        self.count += other.count;
        self.max = self.max.max(other.max);
    }
}

/// Counters of one window (or the whole run).
#[derive(Clone, Debug, Default)]
pub struct Window {
    /// |interval between consecutive setpoints of an episode − [`PERIOD`]|.
    pub jitter: Histogram,
    /// Setpoints computed.
    pub setpoints: u64,
    /// The vehicle's missed control ticks.
    pub missed: u64,
    /// The vehicle's OFFBOARD failsafes.
    pub failsafes: u64,
    /// The companion's link losses.
    pub link_losses: u64,
}

impl Window {
    /// Adds `other`'s counts and samples.
    pub fn merge(&mut self, other: &Window) {
        self.jitter.merge(&other.jitter);
        self.setpoints += other.setpoints;
        self.missed += other.missed;
        self.failsafes += other.failsafes;
        self.link_losses += other.link_losses;
    }
}

/// Windows of a soak: events in, a finished [`Window`] out at each window
/// boundary.
#[derive(Debug)]
pub struct SoakMeter {
    started: Instant,
    window: Duration,
    window_end: Instant,
    index: u64,
    current: Window,
    last_step: Option<Instant>,
    seen_missed: u64,
    seen_failsafes: u64,
    /// Every finished window merged.
    pub total: Window,
}

impl SoakMeter {
    /// A soak started at `started`, with windows of `window`.
    pub fn new(started: Instant, window: Duration) -> SoakMeter {
        SoakMeter {
            started,
            window,
            window_end: started + window,
            index: 0,
            current: Window::default(),
            last_step: None,
            seen_missed: 0,
            seen_failsafes: 0,
            total: Window::default(),
        }
    }

    /// The companion's event `e`, seen at `now`.
    pub fn on_event(&mut self, now: Instant, e: &Event) {
        match e {
            Event::Step(_) => {
                self.current.setpoints += 1;
                if let Some(prev) = self.last_step {
                    self.current.jitter.add((now - prev).abs_diff(PERIOD));
                }
                self.last_step = Some(now);
            }
            // Intervals are taken within an episode only.
            Event::EpisodeStarted(_) | Event::EpisodeEnded(_) => self.last_step = None,
            Event::LinkLost => {
                self.current.link_losses += 1;
                self.last_step = None;
            }
            _ => {}
        }
    }

    /// At `now`, with the vehicle's running totals of missed ticks and
    /// failsafes: the window that just ended (its 1-based index, seconds
    /// since the start, its counters), if one did.
    pub fn poll_window(
        &mut self,
        now: Instant,
        missed_total: u64,
        failsafes_total: u64,
    ) -> Option<(u64, f64, Window)> {
        if now < self.window_end {
            return None;
        }
        self.index += 1;
        let mut w = std::mem::take(&mut self.current);
        w.missed = missed_total - self.seen_missed;
        w.failsafes = failsafes_total - self.seen_failsafes;
        (self.seen_missed, self.seen_failsafes) = (missed_total, failsafes_total);
        self.total.merge(&w);
        // Windows are counted from the start, so a late one does not shift
        // the ones after it.
        while self.window_end <= now {
            self.window_end += self.window;
        }
        Some((
            self.index,
            now.duration_since(self.started).as_secs_f64(),
            w,
        ))
    }

    /// Windows finished.
    pub fn windows(&self) -> u64 {
        self.index
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_percentiles_are_nearest_rank_on_10_us_bins() {
        let mut h = Histogram::default();
        assert_eq!(h.percentile(50.0), Duration::ZERO);
        for us in 1..=100u64 {
            h.add(Duration::from_micros(us * 10 - 5));
        }
        assert_eq!(h.count(), 100);
        assert_eq!(h.percentile(50.0), Duration::from_micros(500));
        assert_eq!(h.percentile(99.0), Duration::from_micros(990));
        assert_eq!(h.max(), Duration::from_micros(995));
        assert_eq!(h.percentile(100.0), Duration::from_micros(995));
        // Beyond 100 ms: the overflow bin answers with the maximum.
        let mut o = Histogram::default();
        o.add(Duration::from_secs(3));
        h.merge(&o);
        assert_eq!(h.count(), 101);
        assert_eq!(h.percentile(100.0), Duration::from_secs(3));
    }

    #[test]
    fn windows_count_from_the_start_and_jitter_stays_inside_episodes() {
        use crate::companion::test_events::step;
        let t0 = Instant::now();
        let mut m = SoakMeter::new(t0, Duration::from_secs(1));
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        m.on_event(at(0), &step(0, 0.0, Some([0.5, 0.5])));
        m.on_event(at(20), &step(17, 0.0, Some([0.5, 0.5])));
        m.on_event(at(30), &Event::EpisodeEnded(1));
        m.on_event(at(40), &step(34, 0.0, Some([0.5, 0.5])));
        m.on_event(at(50), &Event::LinkLost);
        assert!(m.poll_window(at(999), 0, 0).is_none());
        // A late poll (2.5 s) closes one window; the next ends at 3 s.
        let (i, t, w) = m.poll_window(at(2500), 4, 1).unwrap();
        assert_eq!((i, t), (1, 2.5));
        assert_eq!(
            (w.setpoints, w.missed, w.failsafes, w.link_losses),
            (3, 4, 1, 1)
        );
        // One interval (0 → 20 ms), 3.33 ms off the period.
        assert_eq!(w.jitter.count(), 1);
        assert!(m.poll_window(at(2900), 4, 1).is_none());
        let (i, _, w) = m.poll_window(at(3000), 6, 1).unwrap();
        assert_eq!((i, w.setpoints, w.missed, w.failsafes), (2, 0, 2, 0));
        assert_eq!((m.total.setpoints, m.total.missed, m.windows()), (3, 6, 2));
    }
}
