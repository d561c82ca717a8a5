//! Latency samples and their summary, for the study loop's own measurements (decision to
//! applied, policy adoption, transition ingest) and `blendlab study bench`.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencyStats {
    pub n: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

/// The finite samples, sorted, for [`nearest_rank`].
pub fn sorted_finite(samples_ms: &[f64]) -> Vec<f64> {
    let mut sorted: Vec<f64> = samples_ms.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    sorted
}

/// The nearest-rank `q` quantile of `sorted` (empty: zero).
pub fn nearest_rank(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

/// Nearest-rank percentiles of `samples_ms` (empty: all zero).
pub fn summarise(samples_ms: &[f64]) -> LatencyStats {
    let sorted = sorted_finite(samples_ms);
    LatencyStats {
        n: sorted.len(),
        p50_ms: nearest_rank(&sorted, 0.5),
        p99_ms: nearest_rank(&sorted, 0.99),
        max_ms: sorted.last().copied().unwrap_or(0.0),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn percentiles_are_nearest_rank() {
        let samples: Vec<f64> = (1..=100).map(f64::from).collect();
        let s = super::summarise(&samples);
        assert_eq!((s.n, s.p50_ms, s.p99_ms, s.max_ms), (100, 50.0, 99.0, 100.0));
        assert_eq!(super::summarise(&[]).n, 0);
    }
}
