//! Bootstrap counts for an ensemble of critics: each critic weighs each transition by a
//! Poisson(1) count (the online bootstrap), drawn from the transition's own contents, the
//! critic's index and the agent's seed. A transition keeps its counts wherever it sits in the
//! replay (a ring that wraps, or one compacted when a subject is forgotten), a resumed agent
//! draws the same ones, and no state is stored.

use crate::replay::HostBatch;

/// Poisson(1)'s cumulative probabilities for 0..=7 (past 7 the count is 8: 1e-5 of the mass).
const POISSON_1_CDF: [f64; 8] =
    [0.367_879, 0.735_759, 0.919_699, 0.981_012, 0.996_340, 0.999_406, 0.999_917, 0.999_990];

fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

fn poisson_1(unit: f64) -> f32 {
    POISSON_1_CDF.iter().position(|&c| unit < c).unwrap_or(POISSON_1_CDF.len()) as f32
}

/// A row's fingerprint: every number it holds.
fn row_hash(batch: &HostBatch, row: usize, seed: u64) -> u64 {
    let slices = [
        &batch.obs[row * batch.obs_dim..(row + 1) * batch.obs_dim],
        &batch.actions[row * batch.act_dim..(row + 1) * batch.act_dim],
        &batch.rewards[row..=row],
        &batch.next_obs[row * batch.obs_dim..(row + 1) * batch.obs_dim],
    ];
    slices.iter().flat_map(|s| s.iter()).fold(splitmix(seed), |h, v| splitmix(h ^ u64::from(v.to_bits())))
}

/// `[critics][rows]` counts, critic-major (the `[N, B, 1]` layout of the critics' outputs).
pub(crate) fn counts(batch: &HostBatch, critics: usize, seed: u64) -> Vec<f32> {
    let hashes: Vec<u64> = (0..batch.rows).map(|r| row_hash(batch, r, seed)).collect();
    (0..critics as u64)
        .flat_map(|j| {
            hashes.iter().map(move |h| {
                let draw = splitmix(h ^ j.wrapping_mul(0xD1B5_4A32_D192_ED03));
                poisson_1((draw >> 11) as f64 / (1u64 << 53) as f64)
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(rows: usize) -> HostBatch {
        HostBatch {
            rows,
            obs_dim: 2,
            act_dim: 1,
            obs: (0..rows * 2).map(|i| i as f32 * 0.25).collect(),
            actions: (0..rows).map(|i| if i % 2 == 0 { 1.0 } else { -1.0 }).collect(),
            rewards: (0..rows).map(|i| i as f32).collect(),
            next_obs: (0..rows * 2).map(|i| i as f32 * 0.5).collect(),
            terminated: vec![0.0; rows],
            truncated: vec![0.0; rows],
        }
    }

    #[test]
    fn counts_are_poisson_one_per_critic_and_follow_the_rows() {
        let b = batch(4000);
        let c = counts(&b, 3, 7);
        assert_eq!(c.len(), 12_000);
        let mean = c.iter().map(|&v| f64::from(v)).sum::<f64>() / c.len() as f64;
        let zeros = c.iter().filter(|&&v| v == 0.0).count() as f64 / c.len() as f64;
        assert!((mean - 1.0).abs() < 0.03, "mean count {mean}");
        assert!((zeros - (-1.0f64).exp()).abs() < 0.02, "zero fraction {zeros}");
        // The critics differ; the same rows give the same counts, wherever they come.
        assert_ne!(c[..4000], c[4000..8000]);
        assert_eq!(counts(&b, 3, 7), c);
        assert_ne!(counts(&b, 3, 8), c);
    }
}
