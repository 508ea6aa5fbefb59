//! The service's event log: every event numbered and time-stamped, the last `capacity` kept so
//! that a client that reconnects with its last sequence number gets what it missed; waiters are
//! woken on each new event. Bounded: a client that stops reading never makes it grow.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::Serialize;

/// One event as clients see it.
#[derive(Debug, Clone, Serialize)]
pub struct LoggedEvent {
    /// Sequence number, from 1, without gaps.
    pub seq: u64,
    /// Wall-clock time (Unix seconds).
    pub wall_time: f64,
    /// The event (a JSON object with a `kind`).
    #[serde(flatten)]
    pub body: serde_json::Value,
}

/// The most the log holds (bytes of its events' JSON), whatever the count: frame events carry
/// their detail (stars, fibres; kilobytes each), a night's worth of them is hundreds of MB, and
/// held as JSON values they take several times their text. 8 MiB is some 1000 guide frames'
/// events, hours of history for a client that reconnects.
pub const MAX_BYTES: usize = 8 << 20;

/// The last sequence number, the events kept with their sizes, and the sizes' sum.
type Held = (u64, VecDeque<(LoggedEvent, usize)>, usize);

/// The bounded log.
pub struct EventLog {
    inner: Mutex<Held>,
    changed: Condvar,
    capacity: usize,
    max_bytes: usize,
}

impl EventLog {
    /// A log keeping the last `capacity` events.
    pub fn new(capacity: usize) -> Self {
        EventLog::with_max_bytes(capacity, MAX_BYTES)
    }

    /// A log keeping the last `capacity` events, and at most `max_bytes` of them (as JSON).
    pub fn with_max_bytes(capacity: usize, max_bytes: usize) -> Self {
        EventLog {
            inner: Mutex::new((0, VecDeque::new(), 0)),
            changed: Condvar::new(),
            capacity: capacity.max(1),
            max_bytes,
        }
    }

    /// Append an event (`body` must be a JSON object with a `kind`); its sequence number.
    pub fn push(&self, body: serde_json::Value) -> u64 {
        self.push_logged(body).seq
    }

    /// Append an event; the event as clients see it (numbered and time-stamped).
    pub fn push_logged(&self, body: serde_json::Value) -> LoggedEvent {
        let wall_time = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
        // Its size, counted outside the lock (the newest event is always kept).
        let size = serde_json::to_vec(&body).map_or(0, |v| v.len());
        let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        g.0 += 1;
        let seq = g.0;
        let event = LoggedEvent { seq, wall_time, body };
        g.1.push_back((event.clone(), size));
        g.2 += size;
        while g.1.len() > self.capacity || (g.2 > self.max_bytes && g.1.len() > 1) {
            if let Some((_, n)) = g.1.pop_front() {
                g.2 -= n;
            }
        }
        self.changed.notify_all();
        event
    }

    /// The last sequence number given (0: none yet).
    pub fn last_seq(&self) -> u64 {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).0
    }

    /// Events after `seq`, waiting up to `wait` for one when there are none; and whether some
    /// were lost (older than the history kept).
    pub fn since(&self, seq: u64, wait: Duration) -> (Vec<LoggedEvent>, bool) {
        let g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        let (g, _) = self.changed.wait_timeout_while(g, wait, |g| g.0 <= seq).unwrap_or_else(|p| p.into_inner());
        let first = g.1.front().map_or(g.0 + 1, |e| e.0.seq);
        let lost = seq + 1 < first;
        (g.1.iter().filter(|e| e.0.seq > seq).map(|e| e.0.clone()).collect(), lost)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn history_is_bounded_and_a_late_reader_is_told_what_it_lost() {
        let log = EventLog::new(3);
        for k in 0..5 {
            log.push(serde_json::json!({"kind": "test", "k": k}));
        }
        assert_eq!(log.last_seq(), 5);
        let (ev, lost) = log.since(0, Duration::ZERO);
        assert!(lost);
        assert_eq!(ev.iter().map(|e| e.seq).collect::<Vec<_>>(), [3, 4, 5]);
        let (ev, lost) = log.since(3, Duration::ZERO);
        assert!(!lost);
        assert_eq!(ev.len(), 2);
        let (ev, _) = log.since(5, Duration::from_millis(10));
        assert!(ev.is_empty(), "nothing new: the wait times out");
    }

    #[test]
    fn history_is_bounded_in_bytes_too() {
        let log = EventLog::with_max_bytes(1000, 1000);
        let big = "x".repeat(300);
        for k in 0..10 {
            log.push(serde_json::json!({"kind": "test", "k": k, "pad": big}));
        }
        let (ev, lost) = log.since(0, Duration::ZERO);
        assert!(lost && ev.len() == 3, "three of about 330 bytes fit in 1000: {}", ev.len());
        assert_eq!(ev.last().unwrap().seq, 10);
    }
}
