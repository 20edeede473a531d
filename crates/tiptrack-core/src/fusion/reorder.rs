//! Reorder buffer with buffer-and-replay (fusion-math.md §2, option 3): events are kept in time
//! order for `window_ns`, each with the state just after it. A late event is inserted at its true
//! time and the states after it are recomputed, so the result is exactly the in-order one. Events
//! older than the window (relative to the latest arrival) are committed into a base state; data
//! older than that can no longer be placed and is refused (`TooLate`), never treated as current.
//! With `insert_deferred` the recomputation waits until a state is read (or committed), so several
//! late arrivals between two reads cost one replay.

use super::error::Rejection;
use crate::Nanos;
use std::borrow::Cow;
use std::collections::VecDeque;

/// Counters of what the buffer did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReorderStats {
    /// Accepted events that were the newest in time when they arrived.
    pub in_order: u64,
    /// Accepted events that arrived after a newer one and were replayed into place.
    pub late_replayed: u64,
    /// Total later events the late ones were placed before (the states a replay recomputes;
    /// deferred replays recompute them once for several late arrivals).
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
    /// Entries from this index on hold out-of-date states (`insert_deferred`); `entries.len()`
    /// when every state is current.
    stale_from: usize,
    spare: Vec<S>,
    stats: ReorderStats,
}

impl<E, S: Clone + Default> ReorderBuffer<E, S> {
    pub fn new(window_ns: Nanos, base: S) -> Self {
        Self { window_ns, now_ns: None, base, base_t: None, entries: VecDeque::new(), stale_from: 0, spare: Vec::new(), stats: ReorderStats::default() }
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
    pub fn insert_from(&mut self, t_ns: Nanos, key: usize, event: E, step: impl FnMut(&S, &mut S, Nanos, &E)) -> usize {
        let depth = self.insert_deferred(t_ns, key, event);
        self.settle(self.entries.len(), step);
        depth
    }

    /// Insert at its place in time and only mark the states from there on as out of date: they
    /// are recomputed when read (`settled_state_at`, `state_at_with`) or committed (`commit_with`).
    /// Returns how many later events it was placed before.
    pub fn insert_deferred(&mut self, t_ns: Nanos, key: usize, event: E) -> usize {
        let pos = self.entries.partition_point(|e| (e.t_ns, e.key) <= (t_ns, key));
        let state = self.spare.pop().unwrap_or_default();
        self.entries.insert(pos, Entry { t_ns, key, event, state });
        self.stale_from = self.stale_from.min(pos);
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

    /// Recompute the out-of-date states among the first `n` entries with `step(before, after, t, event)`.
    pub fn settle(&mut self, n: usize, mut step: impl FnMut(&S, &mut S, Nanos, &E)) {
        for i in self.stale_from..n {
            let mut s = std::mem::take(&mut self.entries[i].state);
            let e = &self.entries[i];
            step(if i == 0 { &self.base } else { &self.entries[i - 1].state }, &mut s, e.t_ns, &e.event);
            self.entries[i].state = s;
        }
        self.stale_from = self.stale_from.max(n);
    }

    /// Move events older than the window into the base state.
    pub fn commit(&mut self) {
        let Some(now) = self.now_ns else { return };
        while self.entries.front().is_some_and(|e| now - e.t_ns > self.window_ns) {
            assert!(self.stale_from > 0, "an out-of-date state would be committed (use commit_with)");
            let e = self.entries.pop_front().expect("front exists");
            let old = std::mem::replace(&mut self.base, e.state);
            self.spare.push(old);
            self.base_t = Some(e.t_ns);
            self.stats.committed += 1;
            self.stale_from -= 1;
        }
    }

    /// `commit`, recomputing first the out-of-date states that move into the base.
    pub fn commit_with(&mut self, step: impl FnMut(&S, &mut S, Nanos, &E)) {
        let Some(now) = self.now_ns else { return };
        let leaving = self.entries.partition_point(|e| now - e.t_ns > self.window_ns);
        self.settle(leaving, step);
        self.commit();
    }

    /// How many entries are at or before `t_ns`; `Err(oldest)` if `t_ns` is before the oldest time
    /// still held (the base).
    fn held_through(&self, t_ns: Nanos) -> Result<usize, Nanos> {
        let i = self.entries.partition_point(|e| e.t_ns <= t_ns);
        match self.base_t {
            Some(b) if i == 0 && t_ns < b => Err(b),
            _ => Ok(i),
        }
    }

    fn state_after(&self, i: usize) -> &S {
        if i == 0 {
            &self.base
        } else {
            &self.entries[i - 1].state
        }
    }

    /// The state after the last event at or before `t_ns`; `Err(oldest)` if `t_ns` is before the
    /// oldest time still held (the base). Panics if that state is out of date (`insert_deferred`:
    /// read it with `settled_state_at` or `state_at_with`).
    pub fn state_at(&self, t_ns: Nanos) -> Result<&S, Nanos> {
        let i = self.held_through(t_ns)?;
        assert!(i <= self.stale_from, "state at {t_ns} ns is out of date (deferred insert)");
        Ok(self.state_after(i))
    }

    /// `state_at`, recomputing first the out-of-date states up to it.
    pub fn settled_state_at(&mut self, t_ns: Nanos, step: impl FnMut(&S, &mut S, Nanos, &E)) -> Result<&S, Nanos> {
        let i = self.held_through(t_ns)?;
        self.settle(i, step);
        Ok(self.state_after(i))
    }

    /// `state_at` without changing the buffer: an out-of-date state is recomputed into a copy.
    pub fn state_at_with(&self, t_ns: Nanos, mut step: impl FnMut(&S, &mut S, Nanos, &E)) -> Result<Cow<'_, S>, Nanos> {
        let i = self.held_through(t_ns)?;
        if i <= self.stale_from {
            return Ok(Cow::Borrowed(self.state_after(i)));
        }
        let mut s = self.state_after(self.stale_from).clone();
        let mut next = S::default();
        for e in self.entries.range(self.stale_from..i) {
            step(&s, &mut next, e.t_ns, &e.event);
            std::mem::swap(&mut s, &mut next);
        }
        Ok(Cow::Owned(s))
    }

    /// The latest state (after every accepted event). Panics if it is out of date.
    pub fn latest(&self) -> &S {
        assert!(self.stale_from == self.entries.len(), "the latest state is out of date (deferred insert)");
        self.entries.back().map_or(&self.base, |e| &e.state)
    }

    /// Events held, in time order: (t, key, event).
    pub fn events(&self) -> impl Iterator<Item = (Nanos, usize, &E)> {
        self.entries.iter().map(|e| (e.t_ns, e.key, &e.event))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The state after an event: every event so far, in time order.
    fn step(before: &Vec<u32>, after: &mut Vec<u32>, _t: Nanos, e: &u32) {
        after.clone_from(before);
        after.push(*e);
    }

    #[test]
    fn deferred_replay_reads_what_the_eager_one_holds() {
        let (mut eager, mut deferred) = (ReorderBuffer::new(50, Vec::new()), ReorderBuffer::new(50, Vec::new()));
        // (time, arrival): late arrivals, several between two reads, and commits past the window.
        let arrivals = [(10, 12), (30, 31), (20, 33), (15, 34), (40, 45), (35, 46), (90, 95), (60, 96), (75, 120), (72, 121)];
        for (k, &(t, a)) in arrivals.iter().enumerate() {
            for b in [&mut eager, &mut deferred] {
                b.advance(a);
                b.check_age(0, t).unwrap();
            }
            let d1 = eager.insert_from(t, 0, k as u32, step);
            let d2 = deferred.insert_deferred(t, 0, k as u32);
            assert_eq!(d1, d2);
            eager.commit();
            deferred.commit_with(step);
            if k % 3 == 2 {
                for probe in [t - 5, t, a] {
                    let want = eager.state_at(probe).cloned();
                    assert_eq!(deferred.state_at_with(probe, step).map(|s| s.into_owned()), want);
                    assert_eq!(deferred.settled_state_at(probe, step).cloned(), want);
                }
            }
        }
        assert_eq!(eager.stats(), deferred.stats());
        assert!(eager.stats().committed > 0 && eager.stats().late_replayed > 0);
        deferred.settle(deferred.len(), step);
        assert_eq!(deferred.latest(), eager.latest());
    }
}
