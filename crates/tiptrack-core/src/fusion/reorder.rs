//! Reorder buffer with buffer-and-replay (fusion-math.md §2, option 3): events are kept in time
//! order for `window_ns`, each with the state just after it. A late event is inserted at its true
//! time and the states after it are recomputed, so the result is exactly the in-order one. Events
//! older than the window (relative to the latest arrival) are committed into a base state; data
//! older than that can no longer be placed and is refused (`TooLate`), never treated as current.

use super::error::Rejection;
use crate::Nanos;
use std::collections::VecDeque;

/// Counters of what the buffer did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReorderStats {
    /// Accepted events that were the newest in time when they arrived.
    pub in_order: u64,
    /// Accepted events that arrived after a newer one and were replayed into place.
    pub late_replayed: u64,
    /// Total states recomputed by replays.
    pub replay_steps: u64,
    /// The deepest replay (events recomputed for one late arrival).
    pub max_replay_depth: usize,
    /// Events moved out of the window into the base state.
    pub committed: u64,
}

#[derive(Debug)]
struct Entry<E, S> {
    t_ns: Nanos,
    key: usize,
    event: E,
    state: S,
}

/// Time-ordered events `E` (ties broken by `key`, e.g. the sensor index) with the state `S` after
/// each. `S::clone_from` should reuse its allocation: replays copy states and the buffer recycles
/// the states it commits, so steady operation does not allocate.
#[derive(Debug)]
pub struct ReorderBuffer<E, S> {
    window_ns: Nanos,
    now_ns: Option<Nanos>,
    base: S,
    base_t: Option<Nanos>,
    entries: VecDeque<Entry<E, S>>,
    spare: Vec<S>,
    stats: ReorderStats,
}

impl<E, S: Clone + Default> ReorderBuffer<E, S> {
    pub fn new(window_ns: Nanos, base: S) -> Self {
        Self { window_ns, now_ns: None, base, base_t: None, entries: VecDeque::new(), spare: Vec::new(), stats: ReorderStats::default() }
    }

    pub fn window_ns(&self) -> Nanos {
        self.window_ns
    }

    /// The latest arrival time seen.
    pub fn now_ns(&self) -> Option<Nanos> {
        self.now_ns
    }

    pub fn stats(&self) -> ReorderStats {
        self.stats
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Advance the arrival clock (it never goes back).
    pub fn advance(&mut self, arrival_ns: Nanos) {
        self.now_ns = Some(self.now_ns.map_or(arrival_ns, |n| n.max(arrival_ns)));
    }

    /// `TooLate` if `t_ns` is older than the window allows at the current arrival time.
    pub fn check_age(&self, sensor: usize, t_ns: Nanos) -> Result<(), Rejection> {
        let Some(now) = self.now_ns else { return Ok(()) };
        let age_ns = now - t_ns;
        let older_than_base = self.base_t.is_some_and(|b| t_ns <= b);
        if age_ns > self.window_ns || older_than_base {
            return Err(Rejection::TooLate { sensor, t_ns, age_ns, window_ns: self.window_ns });
        }
        Ok(())
    }

    /// Whether an event with exactly this time and key is held.
    pub fn contains(&self, t_ns: Nanos, key: usize) -> bool {
        let i = self.entries.partition_point(|e| (e.t_ns, e.key) < (t_ns, key));
        self.entries.get(i).is_some_and(|e| e.t_ns == t_ns && e.key == key)
    }

    /// Insert at its place in time and recompute the states from there with `step(state, t, event)`
    /// (`state` holds the state before the event on entry). Returns how many later events were replayed.
    /// The caller checks the age first (`check_age`).
    pub fn insert(&mut self, t_ns: Nanos, key: usize, event: E, mut step: impl FnMut(&mut S, Nanos, &E)) -> usize {
        self.insert_from(t_ns, key, event, |before, s, t, e| {
            s.clone_from(before);
            step(s, t, e)
        })
    }

    /// `insert` with `step(before, after, t, event)`, which writes the state after the event into
    /// `after` (a recycled state) from the one before it, so it need not be copied first.
    pub fn insert_from(&mut self, t_ns: Nanos, key: usize, event: E, mut step: impl FnMut(&S, &mut S, Nanos, &E)) -> usize {
        let pos = self.entries.partition_point(|e| (e.t_ns, e.key) <= (t_ns, key));
        let state = self.spare.pop().unwrap_or_default();
        self.entries.insert(pos, Entry { t_ns, key, event, state });
        for i in pos..self.entries.len() {
            let mut s = std::mem::take(&mut self.entries[i].state);
            let e = &self.entries[i];
            step(if i == 0 { &self.base } else { &self.entries[i - 1].state }, &mut s, e.t_ns, &e.event);
            self.entries[i].state = s;
        }
        let depth = self.entries.len() - pos - 1;
        if depth == 0 {
            self.stats.in_order += 1;
        } else {
            self.stats.late_replayed += 1;
            self.stats.replay_steps += depth as u64;
            self.stats.max_replay_depth = self.stats.max_replay_depth.max(depth);
        }
        depth
    }

    /// Move events older than the window into the base state.
    pub fn commit(&mut self) {
        let Some(now) = self.now_ns else { return };
        while self.entries.front().is_some_and(|e| now - e.t_ns > self.window_ns) {
            let e = self.entries.pop_front().expect("front exists");
            let old = std::mem::replace(&mut self.base, e.state);
            self.spare.push(old);
            self.base_t = Some(e.t_ns);
            self.stats.committed += 1;
        }
    }

    /// The state after the last event at or before `t_ns`; `Err(oldest)` if `t_ns` is before the
    /// oldest time still held (the base).
    pub fn state_at(&self, t_ns: Nanos) -> Result<&S, Nanos> {
        let i = self.entries.partition_point(|e| e.t_ns <= t_ns);
        if i > 0 {
            return Ok(&self.entries[i - 1].state);
        }
        match self.base_t {
            Some(b) if t_ns < b => Err(b),
            _ => Ok(&self.base),
        }
    }

    /// The latest state (after every accepted event).
    pub fn latest(&self) -> &S {
        self.entries.back().map_or(&self.base, |e| &e.state)
    }

    /// Events held, in time order: (t, key, event).
    pub fn events(&self) -> impl Iterator<Item = (Nanos, usize, &E)> {
        self.entries.iter().map(|e| (e.t_ns, e.key, &e.event))
    }
}
