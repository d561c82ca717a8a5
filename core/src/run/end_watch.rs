//! What a learner running until the study is done has heard of each session's end, so that it
//! never waits without bound: a subject whose station has gone (its liveliness token withdrawn)
//! without its end being heard is overdue once `grace` has passed, and the learner stops with a
//! message naming each such subject and what it did hear. A station that registers again (a
//! re-run) clears it.
//!
//! An end is heard twice: as a broadcast status (for every watcher) and as the station's query
//! for its acknowledgement. The learner must not stop between the two: a station whose query
//! finds no learner waits out its whole acknowledgement timeout. So an end heard only as a
//! broadcast lets the learner stop once its station has gone or `grace` has passed.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::{Duration, Instant};

/// A subject as the learner knows it: (subject id, agent name on the learner).
pub type SubjectAgent = (String, String);

#[derive(Debug, Default, Clone)]
struct Heard {
    station: Option<String>,
    session: Option<String>,
    transitions: u64,
    last_state: Option<String>,
    ended: bool,
    /// When the end was first heard.
    ended_at: Option<Instant>,
    /// The station has the acknowledgement it waits for.
    acknowledged: bool,
}

#[derive(Debug)]
pub struct EndWatch {
    expected: BTreeSet<SubjectAgent>,
    heard: BTreeMap<SubjectAgent, Heard>,
    /// Stations whose token went, and when.
    gone_since: HashMap<String, Instant>,
    grace: Duration,
}

impl EndWatch {
    pub fn new(expected: BTreeSet<SubjectAgent>, grace: Duration) -> Self {
        Self { expected, heard: BTreeMap::new(), gone_since: HashMap::new(), grace }
    }

    fn entry(&mut self, subject: &str, agent: &str) -> &mut Heard {
        self.heard.entry((subject.to_string(), agent.to_string())).or_default()
    }

    /// `station` registered `session` of `subject` with `agent`.
    pub fn registered(&mut self, subject: &str, agent: &str, station: &str, session: &str) {
        let heard = self.entry(subject, agent);
        heard.station = Some(station.into());
        heard.session = Some(session.into());
        self.gone_since.remove(station);
    }

    pub fn transition(&mut self, subject: &str, agent: &str) {
        self.entry(subject, agent).transitions += 1;
    }

    /// A status of `subject`'s session, broadcast, heard at `now`; `done` and `failed` end it.
    pub fn status(&mut self, subject: &str, agent: &str, state: &str, now: Instant) {
        let heard = self.entry(subject, agent);
        heard.last_state = Some(state.into());
        if matches!(state, "done" | "failed") && !heard.ended {
            heard.ended = true;
            heard.ended_at = Some(now);
        }
    }

    /// The final status of `subject`'s session came as the station's query and was answered.
    pub fn end_acknowledged(&mut self, subject: &str, agent: &str, state: &str, now: Instant) {
        self.status(subject, agent, state, now);
        let heard = self.entry(subject, agent);
        heard.acknowledged |= heard.ended;
    }

    /// `station`'s liveliness token appeared (`alive`) or went.
    pub fn station_alive(&mut self, station: &str, alive: bool, now: Instant) {
        if alive {
            self.gone_since.remove(station);
        } else {
            self.gone_since.entry(station.into()).or_insert(now);
        }
    }

    /// Every expected subject's end is heard and no station still waits for its acknowledgement
    /// at `now` (see the module's comment).
    pub fn all_ended(&self, now: Instant) -> bool {
        self.expected.iter().all(|k| {
            self.heard.get(k).is_some_and(|h| {
                let station_gone = h.station.as_ref().is_some_and(|s| self.gone_since.contains_key(s));
                let waited_out = h.ended_at.is_some_and(|at| now.saturating_duration_since(at) >= self.grace);
                h.ended && (h.acknowledged || station_gone || waited_out)
            })
        })
    }

    /// The subjects whose station left more than `grace` before `now` without their end being
    /// heard, each with what was heard of it; `None` while there are none.
    pub fn overdue(&self, now: Instant) -> Option<String> {
        let lines: Vec<String> = self
            .expected
            .iter()
            .filter_map(|key| {
                let heard = self.heard.get(key)?;
                let station = heard.station.as_ref()?;
                let gone = *self.gone_since.get(station)?;
                let waited = now.saturating_duration_since(gone);
                (!heard.ended && waited > self.grace).then(|| {
                    format!(
                        "subject `{}` (agent `{}`): station `{station}` left {:.1} s ago without ending session `{}`; \
                         heard {} transitions, last status `{}`",
                        key.0,
                        key.1,
                        waited.as_secs_f64(),
                        heard.session.as_deref().unwrap_or("?"),
                        heard.transitions,
                        heard.last_state.as_deref().unwrap_or("none"),
                    )
                })
            })
            .collect();
        if lines.is_empty() {
            return None;
        }
        let waiting = self.expected.iter().filter(|k| !self.heard.get(*k).is_some_and(|h| h.ended)).count();
        Some(format!(
            "the end of {} session(s) was never heard ({waiting} of {} subjects not ended; a station's end is \
             acknowledged, so it died or lost the network): {}",
            lines.len(),
            self.expected.len(),
            lines.join("; ")
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn watch() -> EndWatch {
        let expected = [("a", "a"), ("b", "b")].iter().map(|(s, g)| (s.to_string(), g.to_string())).collect();
        EndWatch::new(expected, Duration::from_secs(5))
    }

    #[test]
    fn a_station_gone_without_its_end_is_named_once_the_grace_has_passed() {
        let mut w = watch();
        let t0 = Instant::now();
        w.registered("a", "a", "st-a", "a-1");
        w.registered("b", "b", "st-b", "b-1");
        w.transition("b", "b");
        w.status("b", "b", "evaluating", t0);
        w.status("a", "a", "done", t0);
        w.station_alive("st-a", false, t0);
        w.station_alive("st-b", false, t0);
        assert!(w.overdue(t0 + Duration::from_secs(4)).is_none(), "within the grace");
        let message = w.overdue(t0 + Duration::from_secs(6)).expect("b is overdue");
        assert!(message.contains("subject `b`") && message.contains("st-b") && message.contains("1 transitions"));
        assert!(message.contains("`evaluating`") && !message.contains("subject `a`"), "{message}");
        assert!(!w.all_ended(t0));
        w.status("b", "b", "failed", t0);
        assert!(w.all_ended(t0) && w.overdue(t0 + Duration::from_secs(60)).is_none(), "both stations gone");
    }

    #[test]
    fn a_re_registration_or_a_returning_token_clears_a_gone_station() {
        let mut w = watch();
        let t0 = Instant::now();
        w.registered("a", "a", "st-a", "a-1");
        w.station_alive("st-a", false, t0);
        w.station_alive("st-a", true, t0);
        assert!(w.overdue(t0 + Duration::from_secs(60)).is_none());
        w.station_alive("st-a", false, t0);
        w.registered("a", "a", "w2", "a-2");
        assert!(w.overdue(t0 + Duration::from_secs(60)).is_none(), "re-run elsewhere");
        assert!(!w.all_ended(t0), "never ended; a subject never registered is not overdue either");
    }

    /// The race that held stations for their whole acknowledgement timeout: the last station's
    /// broadcast end reached the learner, which stopped before that station's query came.
    #[test]
    fn a_broadcast_end_waits_for_its_acknowledgement_while_the_station_is_there() {
        let mut w = watch();
        let t0 = Instant::now();
        w.registered("a", "a", "st-a", "a-1");
        w.registered("b", "b", "st-b", "b-1");
        w.end_acknowledged("a", "a", "done", t0);
        w.status("b", "b", "done", t0);
        assert!(!w.all_ended(t0 + Duration::from_secs(1)), "st-b is still there, waiting for its answer");
        assert!(w.all_ended(t0 + Duration::from_secs(5)), "after the grace the station has stopped waiting");
        w.end_acknowledged("b", "b", "done", t0 + Duration::from_secs(1));
        assert!(w.all_ended(t0 + Duration::from_secs(1)), "answered");
        let mut gone = watch();
        gone.registered("a", "a", "st-a", "a-1");
        gone.registered("b", "b", "st-b", "b-1");
        gone.end_acknowledged("a", "a", "done", t0);
        gone.status("b", "b", "done", t0);
        gone.station_alive("st-b", false, t0);
        assert!(gone.all_ended(t0), "a station that has gone waits for nothing");
        let mut unended = watch();
        unended.end_acknowledged("a", "a", "evaluating", t0);
        assert!(!unended.entry("a", "a").acknowledged, "only an end is acknowledged");
    }
}
