//! Every Prometheus metric blendlab exports, in one registry per process. Names follow
//! Prometheus's conventions: prefix `blendlab_`, base units (seconds), `_total` for counters.
//! A process registers all families; the ones it never touches export nothing (vectors without
//! labels yet) or zero.

use prometheus::{
    Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGaugeVec, Opts, Registry, exponential_buckets,
};

#[derive(Debug, thiserror::Error)]
#[error("metrics: {0}")]
pub struct MetricsError(#[from] prometheus::Error);

/// Station families, labelled by `station` (and `subject` where it helps a dashboard).
#[derive(Debug, Clone)]
pub struct StationMetrics {
    pub env_steps: IntCounterVec,
    pub decisions: IntCounterVec,
    pub disturbed: IntGaugeVec,
    pub emotion_samples: IntCounterVec,
    pub emotion_age_seconds: prometheus::GaugeVec,
    pub stale_steps: IntCounterVec,
    pub transitions_sent: IntCounterVec,
    pub policy_version: IntGaugeVec,
    pub policy_version_lag: IntGaugeVec,
    pub lockstep_timeouts: IntCounterVec,
    pub sessions: IntGaugeVec,
    pub rejected: IntCounterVec,
}

/// Learner families, labelled by `agent` or `reason`.
#[derive(Debug, Clone)]
pub struct LearnerMetrics {
    pub transitions_received: IntCounter,
    pub transitions_accepted: IntCounterVec,
    pub transitions_duplicated: IntCounterVec,
    pub messages_rejected: IntCounterVec,
    pub updates: IntCounterVec,
    pub update_duration_seconds: HistogramVec,
    pub policy_version: IntGaugeVec,
    pub replay_transitions: IntGaugeVec,
    pub offline_phases: IntCounterVec,
}

/// A perception process's families.
#[derive(Debug, Clone)]
pub struct PerceptionMetrics {
    pub frames: IntCounter,
    pub faces: IntCounter,
    pub latency_seconds: Histogram,
    pub samples_published: IntCounter,
}

#[derive(Debug, Clone)]
pub struct Metrics {
    pub registry: Registry,
    pub station: StationMetrics,
    pub learner: LearnerMetrics,
    pub perception: PerceptionMetrics,
}

fn counter_vec(r: &Registry, name: &str, help: &str, labels: &[&str]) -> Result<IntCounterVec, MetricsError> {
    let m = IntCounterVec::new(Opts::new(name, help), labels)?;
    r.register(Box::new(m.clone()))?;
    Ok(m)
}

fn gauge_vec(r: &Registry, name: &str, help: &str, labels: &[&str]) -> Result<IntGaugeVec, MetricsError> {
    let m = IntGaugeVec::new(Opts::new(name, help), labels)?;
    r.register(Box::new(m.clone()))?;
    Ok(m)
}

fn counter(r: &Registry, name: &str, help: &str) -> Result<IntCounter, MetricsError> {
    let m = IntCounter::new(name, help)?;
    r.register(Box::new(m.clone()))?;
    Ok(m)
}

impl Metrics {
    pub fn new() -> Result<Self, MetricsError> {
        let r = Registry::new_custom(Some("blendlab".into()), None)?;
        let st = &["station"];
        let station = StationMetrics {
            env_steps: counter_vec(&r, "env_steps_total", "Game steps flown", st)?,
            decisions: counter_vec(
                &r,
                "decisions_total",
                "Blending decisions by who got control (human, autopilot; stale emotion counts as autopilot)",
                &["station", "controller"],
            )?,
            disturbed: gauge_vec(&r, "disturbance_active", "1 while the disturbance (fog) is on", st)?,
            emotion_samples: counter_vec(&r, "emotion_samples_total", "Emotion samples the station used", st)?,
            emotion_age_seconds: {
                let m = prometheus::GaugeVec::new(
                    Opts::new("emotion_sample_age_seconds", "Age of the newest emotion sample"),
                    st,
                )?;
                r.register(Box::new(m.clone()))?;
                m
            },
            stale_steps: counter_vec(
                &r,
                "stale_emotion_steps_total",
                "Steps the autopilot flew for stale emotion",
                st,
            )?,
            transitions_sent: counter_vec(&r, "transitions_sent_total", "Transitions published to the learner", st)?,
            policy_version: gauge_vec(&r, "station_policy_version", "Policy version the station flies", st)?,
            policy_version_lag: gauge_vec(
                &r,
                "policy_version_lag",
                "Newest policy version received minus the one flown",
                st,
            )?,
            lockstep_timeouts: counter_vec(
                &r,
                "lockstep_timeouts_total",
                "Lockstep waits that timed out (the station flew on with its last policy)",
                st,
            )?,
            sessions: gauge_vec(&r, "sessions", "Sessions by state", &["state"])?,
            rejected: counter_vec(&r, "station_messages_rejected_total", "Incoming messages a station refused", st)?,
        };
        let ag = &["agent"];
        let learner = LearnerMetrics {
            transitions_received: counter(&r, "transitions_received_total", "Messages on the transition keys")?,
            transitions_accepted: counter_vec(&r, "transitions_accepted_total", "Transitions taken by an agent", ag)?,
            transitions_duplicated: counter_vec(
                &r,
                "transitions_duplicated_total",
                "Transitions dropped as already taken",
                ag,
            )?,
            messages_rejected: counter_vec(
                &r,
                "messages_rejected_total",
                "Messages the learner refused, by reason",
                &["reason"],
            )?,
            updates: counter_vec(&r, "learner_updates_total", "Gradient steps", ag)?,
            update_duration_seconds: {
                let m = HistogramVec::new(
                    HistogramOpts::new("learner_update_duration_seconds", "Wall time of one gradient step")
                        .buckets(exponential_buckets(1e-4, 2.0, 14)?),
                    ag,
                )?;
                r.register(Box::new(m.clone()))?;
                m
            },
            policy_version: gauge_vec(&r, "learner_policy_version", "Newest policy version published", ag)?,
            replay_transitions: gauge_vec(&r, "replay_transitions", "Transitions in the agent's replay", ag)?,
            offline_phases: counter_vec(&r, "offline_phases_total", "Offline update phases done", ag)?,
        };
        let perception = PerceptionMetrics {
            frames: counter(&r, "perception_frames_total", "Camera frames processed")?,
            faces: counter(&r, "perception_faces_total", "Frames with a face found")?,
            latency_seconds: {
                let m = Histogram::with_opts(
                    HistogramOpts::new("perception_latency_seconds", "Frame in hand to probabilities out")
                        .buckets(exponential_buckets(1e-3, 2.0, 12)?),
                )?;
                r.register(Box::new(m.clone()))?;
                m
            },
            samples_published: counter(&r, "emotion_samples_published_total", "Emotion samples published")?,
        };
        Ok(Self { registry: r, station, learner, perception })
    }

    /// The registry in Prometheus's text exposition format.
    pub fn encode(&self) -> String {
        prometheus::TextEncoder::new().encode_to_string(&self.registry.gather()).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A registry with one series of every family (vectors appear only once labelled).
    fn touched() -> Metrics {
        let m = Metrics::new().expect("metrics");
        let st = &m.station;
        for c in [
            &st.env_steps,
            &st.emotion_samples,
            &st.stale_steps,
            &st.transitions_sent,
            &st.lockstep_timeouts,
            &st.rejected,
        ] {
            c.with_label_values(&["s"]).inc();
        }
        for g in [&st.disturbed, &st.policy_version, &st.policy_version_lag] {
            g.with_label_values(&["s"]).set(1);
        }
        st.emotion_age_seconds.with_label_values(&["s"]).set(0.5);
        st.decisions.with_label_values(&["s", "human"]).inc();
        st.sessions.with_label_values(&["training"]).inc();
        let l = &m.learner;
        for c in [&l.transitions_accepted, &l.transitions_duplicated, &l.updates, &l.offline_phases] {
            c.with_label_values(&["a"]).inc();
        }
        l.messages_rejected.with_label_values(&["schema"]).inc();
        l.update_duration_seconds.with_label_values(&["a"]).observe(0.001);
        l.policy_version.with_label_values(&["a"]).set(1);
        l.replay_transitions.with_label_values(&["a"]).set(1);
        m
    }

    /// Every family name, with the suffixes a histogram adds.
    fn exported_names() -> Vec<String> {
        let metrics = touched();
        let mut names = Vec::new();
        for family in metrics.registry.gather() {
            let name = family.name().to_string();
            if family.get_field_type() == prometheus::proto::MetricType::HISTOGRAM {
                for suffix in ["_bucket", "_sum", "_count"] {
                    names.push(format!("{name}{suffix}"));
                }
            }
            names.push(name);
        }
        names
    }

    #[test]
    fn every_metric_the_grafana_dashboard_queries_is_exported() {
        let dashboard = include_str!("../../../dashboards/grafana/blendlab-study.json");
        let json: serde_json::Value = serde_json::from_str(dashboard).expect("the dashboard is JSON");
        let exported = exported_names();
        let mut queried = 0;
        for panel in json["panels"].as_array().expect("panels") {
            for target in panel["targets"].as_array().expect("targets") {
                let expr = target["expr"].as_str().expect("expr");
                for word in expr.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')) {
                    if word.starts_with("blendlab_") {
                        queried += 1;
                        assert!(
                            exported.iter().any(|n| n == word),
                            "`{word}` (panel {}) is not exported",
                            panel["title"]
                        );
                    }
                }
            }
        }
        assert!(queried > 20, "{queried}");
    }

    #[test]
    fn names_follow_prometheus_conventions() {
        let metrics = touched();
        for family in metrics.registry.gather() {
            let name = family.name();
            assert!(name.starts_with("blendlab_"), "{name}");
            let counter = family.get_field_type() == prometheus::proto::MetricType::COUNTER;
            assert_eq!(counter, name.ends_with("_total"), "{name}: counters, and only counters, end in _total");
        }
    }
}
