//! Prometheus self-check: register a counter, a gauge and a histogram, encode the registry in the
//! text exposition format, and parse the text back.

use std::collections::BTreeMap;

use prometheus::{Encoder as _, Histogram, HistogramOpts, IntCounter, IntGauge, Registry, TextEncoder};
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum ExpositionError {
    #[error("prometheus: {0}")]
    Prometheus(#[from] prometheus::Error),
    #[error("exposition line {line}: {message}: `{text}`")]
    Parse { line: usize, message: String, text: String },
}

#[derive(Debug, Clone, Serialize)]
pub struct Exposition {
    pub content_type: String,
    pub text_bytes: usize,
    /// Every sample of the exposition: `name{labels}` -> value.
    pub samples: BTreeMap<String, f64>,
}

pub fn encode_and_parse() -> Result<Exposition, ExpositionError> {
    let registry = Registry::new_custom(Some("blendlab_selfcheck".into()), None)?;
    let steps = IntCounter::new("steps_total", "Simulation steps taken by the self-check")?;
    let stations = IntGauge::new("stations", "Stations currently connected")?;
    let latency = Histogram::with_opts(
        HistogramOpts::new("latency_seconds", "Round-trip latency").buckets(vec![0.001, 0.01, 0.1]),
    )?;
    registry.register(Box::new(steps.clone()))?;
    registry.register(Box::new(stations.clone()))?;
    registry.register(Box::new(latency.clone()))?;
    steps.inc_by(1000);
    stations.set(3);
    for seconds in [0.0005, 0.005, 0.05, 0.5] {
        latency.observe(seconds);
    }
    let encoder = TextEncoder::new();
    let text = encoder.encode_to_string(&registry.gather())?;
    Ok(Exposition {
        content_type: encoder.format_type().to_string(),
        text_bytes: text.len(),
        samples: parse_exposition(&text)?,
    })
}

/// Parses the sample lines of a text exposition (`name{labels} value [timestamp]`).
pub fn parse_exposition(text: &str) -> Result<BTreeMap<String, f64>, ExpositionError> {
    let mut samples = BTreeMap::new();
    for (index, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let parse_err =
            |message: &str| ExpositionError::Parse { line: index + 1, message: message.into(), text: raw.into() };
        // Label values may contain spaces, so split after the closing brace when there is one.
        let split_at = match line.rfind('}') {
            Some(brace) => brace + 1,
            None => line.find(char::is_whitespace).ok_or_else(|| parse_err("no value"))?,
        };
        let (series, rest) = line.split_at(split_at);
        let value_text = rest.split_whitespace().next().ok_or_else(|| parse_err("no value"))?;
        let value = match value_text {
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            other => other.parse::<f64>().map_err(|_| parse_err("value is not a number"))?,
        };
        samples.insert(series.trim().to_string(), value);
    }
    Ok(samples)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_labels_with_spaces_and_infinities() {
        let text = "# HELP x y\n# TYPE x counter\nx_total 3\nh_bucket{le=\"+Inf\",who=\"a b\"} 4\nweird +Inf\n";
        let samples = parse_exposition(text).expect("parse");
        assert_eq!(samples["x_total"], 3.0);
        assert_eq!(samples["h_bucket{le=\"+Inf\",who=\"a b\"}"], 4.0);
        assert!(samples["weird"].is_infinite());
    }

    #[test]
    fn rejects_a_line_without_a_number() {
        let err = parse_exposition("ok 1\nbroken{a=\"b\"} pony\n").expect_err("must fail");
        assert!(err.to_string().contains("line 2"), "{err}");
    }
}
