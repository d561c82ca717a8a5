//! What a learner running until the study is done has heard of each session's end, so that it
//! never waits without bound: a subject whose station has gone (its liveliness token withdrawn)
//! without its end being heard is overdue once `grace` has passed, and the learner stops with a
//! message naming each such subject and what it did hear. A station that registers again (a
//! re-run) clears it.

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

    /// A status of `subject`'s session; `done` and `failed` end it.
    pub fn status(&mut self, subject: &str, agent: &str, state: &str) {
        let heard = self.entry(subject, agent);
        heard.last_state = Some(state.into());
        heard.ended |= matches!(state, "done" | "failed");
    }

    /// `station`'s liveliness token appeared (`alive`) or went.
    pub fn station_alive(&mut self, station: &str, alive: bool, now: Instant) {
        if alive {
            self.gone_since.remove(station);
        } else {
            self.gone_since.entry(station.into()).or_insert(now);
        }
    }

    /// Every expected subject's end is heard.
    pub fn all_ended(&self) -> bool {
        self.expected.iter().all(|k| self.heard.get(k).is_some_and(|h| h.ended))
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
        w.status("b", "b", "evaluating");
        w.status("a", "a", "done");
        w.station_alive("st-a", false, t0);
        w.station_alive("st-b", false, t0);
        assert!(w.overdue(t0 + Duration::from_secs(4)).is_none(), "within the grace");
        let message = w.overdue(t0 + Duration::from_secs(6)).expect("b is overdue");
        assert!(message.contains("subject `b`") && message.contains("st-b") && message.contains("1 transitions"));
        assert!(message.contains("`evaluating`") && !message.contains("subject `a`"), "{message}");
        assert!(!w.all_ended());
        w.status("b", "b", "failed");
        assert!(w.all_ended() && w.overdue(t0 + Duration::from_secs(60)).is_none());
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
        assert!(!w.all_ended(), "never ended; a subject never registered is not overdue either");
    }
}
