//! The companion's deadlines in one table: every instant at which the
//! machine must act without being given a message, so
//! [`Companion::poll_timeout`](super::Companion::poll_timeout) is a minimum
//! over one array instead of a hand-written merge of loose fields.
//!
//! Times of past events that only gate a decision taken when a message
//! arrives (when a state was answered, when the envelope tripped) are not
//! deadlines: they never wake the machine, so they stay with their data.

use std::time::{Duration, Instant};

/// A deadline of the machine. The order is the order in which due timers
/// are handled: the heartbeat is sent before the status snapshot that
/// counts it, and a lost link is noticed before a retry that it forbids.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Timer {
    /// The next HEARTBEAT.
    Heartbeat,
    /// The next [`Event::Status`](super::Event::Status).
    Status,
    /// The newest state goes stale unless another arrives first.
    Stale,
    /// Shutdown gives up waiting for the vehicle's confirmation.
    ShutdownGrace,
    /// Shutdown repeats its disarm (or AUTO) request.
    ShutdownRepeat,
    /// Arming and mode requests may be repeated.
    Retry,
}

impl Timer {
    /// Every timer, in handling order.
    pub const ALL: [Timer; 6] = [
        Timer::Heartbeat,
        Timer::Status,
        Timer::Stale,
        Timer::ShutdownGrace,
        Timer::ShutdownRepeat,
        Timer::Retry,
    ];

    fn index(self) -> usize {
        self as usize
    }
}

/// When each [`Timer`] is due; `None` while it is not running.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Timers([Option<Instant>; Timer::ALL.len()]);

impl Timers {
    /// Starts (or moves) `timer` to fire at `at`.
    pub fn set(&mut self, timer: Timer, at: Instant) {
        self.0[timer.index()] = Some(at);
    }

    /// Stops `timer`.
    pub fn clear(&mut self, timer: Timer) {
        self.0[timer.index()] = None;
    }

    /// When `timer` is due, if it runs.
    pub fn get(&self, timer: Timer) -> Option<Instant> {
        self.0[timer.index()]
    }

    /// `timer` runs and is due at `now`.
    pub fn is_expired(&self, timer: Timer, now: Instant) -> bool {
        self.get(timer).is_some_and(|at| now >= at)
    }

    /// The earliest running timer's deadline.
    pub fn next_timeout(&self) -> Option<Instant> {
        self.0.iter().flatten().min().copied()
    }

    /// The timers due at `now`, in handling order. The iterator works on a
    /// copy of the table, so the caller may re-arm timers while it runs.
    pub fn expired(&self, now: Instant) -> impl Iterator<Item = Timer> {
        let table = *self;
        Timer::ALL
            .into_iter()
            .filter(move |&t| table.is_expired(t, now))
    }
}

/// The tick after `due` for a timer of `period`, skipping missed ticks so a
/// late call does not cause a burst.
pub fn next_tick(due: Instant, now: Instant, period: Duration) -> Instant {
    let next = due + period;
    if next > now {
        next
    } else {
        now + period
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(t0: Instant, ms: u64) -> Instant {
        t0 + Duration::from_millis(ms)
    }

    #[test]
    fn an_empty_table_has_no_timeout() {
        let t = Timers::default();
        assert_eq!(t.next_timeout(), None);
        assert_eq!(t.expired(Instant::now()).count(), 0);
        for timer in Timer::ALL {
            assert_eq!(t.get(timer), None);
        }
    }

    #[test]
    fn every_timer_has_its_own_slot() {
        let t0 = Instant::now();
        let mut t = Timers::default();
        for (i, timer) in Timer::ALL.into_iter().enumerate() {
            t.set(timer, ms(t0, i as u64));
        }
        for (i, timer) in Timer::ALL.into_iter().enumerate() {
            assert_eq!(t.get(timer), Some(ms(t0, i as u64)));
        }
    }

    #[test]
    fn next_timeout_is_the_earliest_set_timer() {
        let t0 = Instant::now();
        let mut t = Timers::default();
        t.set(Timer::Heartbeat, ms(t0, 1000));
        assert_eq!(t.next_timeout(), Some(ms(t0, 1000)));
        t.set(Timer::Retry, ms(t0, 500));
        t.set(Timer::Status, ms(t0, 700));
        assert_eq!(t.next_timeout(), Some(ms(t0, 500)));
        // Moving a timer later makes the next one the earliest.
        t.set(Timer::Retry, ms(t0, 2000));
        assert_eq!(t.next_timeout(), Some(ms(t0, 700)));
    }

    #[test]
    fn a_cleared_timer_neither_counts_nor_expires() {
        let t0 = Instant::now();
        let mut t = Timers::default();
        t.set(Timer::Stale, ms(t0, 100));
        t.set(Timer::Heartbeat, ms(t0, 1000));
        t.clear(Timer::Stale);
        assert_eq!(t.get(Timer::Stale), None);
        assert_eq!(t.next_timeout(), Some(ms(t0, 1000)));
        assert!(!t.is_expired(Timer::Stale, ms(t0, 5000)));
        assert_eq!(
            t.expired(ms(t0, 5000)).collect::<Vec<_>>(),
            [Timer::Heartbeat]
        );
        t.clear(Timer::Heartbeat);
        assert_eq!(t.next_timeout(), None);
        // Clearing a timer that is not running changes nothing.
        t.clear(Timer::Retry);
        assert_eq!(t, Timers::default());
    }

    #[test]
    fn a_timer_expires_at_its_deadline_not_before() {
        let t0 = Instant::now();
        let mut t = Timers::default();
        t.set(Timer::Retry, ms(t0, 500));
        assert!(!t.is_expired(Timer::Retry, ms(t0, 499)));
        assert!(t.is_expired(Timer::Retry, ms(t0, 500)));
        assert!(t.is_expired(Timer::Retry, ms(t0, 501)));
        assert_eq!(t.expired(ms(t0, 499)).count(), 0);
    }

    #[test]
    fn expired_timers_come_in_handling_order_not_deadline_order() {
        let t0 = Instant::now();
        let mut t = Timers::default();
        // Deadlines in the reverse of the table's order.
        t.set(Timer::Retry, ms(t0, 10));
        t.set(Timer::Stale, ms(t0, 20));
        t.set(Timer::Status, ms(t0, 30));
        t.set(Timer::Heartbeat, ms(t0, 40));
        t.set(Timer::ShutdownGrace, ms(t0, 90));
        assert_eq!(
            t.expired(ms(t0, 50)).collect::<Vec<_>>(),
            [Timer::Heartbeat, Timer::Status, Timer::Stale, Timer::Retry]
        );
        assert_eq!(
            t.expired(ms(t0, 25)).collect::<Vec<_>>(),
            [Timer::Stale, Timer::Retry]
        );
    }

    #[test]
    fn re_arming_during_expiry_does_not_disturb_the_iteration() {
        let t0 = Instant::now();
        let mut t = Timers::default();
        t.set(Timer::Heartbeat, ms(t0, 10));
        t.set(Timer::Status, ms(t0, 10));
        let now = ms(t0, 10);
        let mut seen = Vec::new();
        for timer in t.expired(now) {
            seen.push(timer);
            t.clear(Timer::Status);
            t.set(timer, ms(t0, 1000));
        }
        assert_eq!(seen, [Timer::Heartbeat, Timer::Status]);
        assert_eq!(t.next_timeout(), Some(ms(t0, 1000)));
    }

    #[test]
    fn next_tick_keeps_the_period_and_skips_missed_ticks() {
        let t0 = Instant::now();
        let p = Duration::from_millis(100);
        // On time or slightly late: the grid is kept.
        assert_eq!(next_tick(ms(t0, 100), ms(t0, 100), p), ms(t0, 200));
        assert_eq!(next_tick(ms(t0, 100), ms(t0, 150), p), ms(t0, 200));
        // A whole period or more late: one tick from now, no burst.
        assert_eq!(next_tick(ms(t0, 100), ms(t0, 200), p), ms(t0, 300));
        assert_eq!(next_tick(ms(t0, 100), ms(t0, 450), p), ms(t0, 550));
    }
}
