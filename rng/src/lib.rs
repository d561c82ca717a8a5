//! The seeded generator every simulation here draws from.
//!
//! xoshiro256** seeded through SplitMix64: small, fast, and the same numbers on every platform.
//! Gymnasium's PCG64 stream is not reproduced (terrain differs per seed, distributions do not).

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rng {
    state: [u64; 4],
}

fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut x = seed;
        Self { state: [splitmix64(&mut x), splitmix64(&mut x), splitmix64(&mut x), splitmix64(&mut x)] }
    }

    /// A generator for a named sub-stream of `seed`, independent of the main one, so that adding
    /// draws to one stream (a disturbance schedule, say) never shifts another (the physics).
    pub fn derived(seed: u64, stream: u64) -> Self {
        Self::new(splitmix64(&mut (seed ^ stream.wrapping_mul(0xD1B5_4A32_D192_ED03))))
    }

    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.state;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [low, high).
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.unit()
    }

    /// Uniform integer in [low, high), like numpy's `integers`.
    pub fn integers(&mut self, low: i64, high: i64) -> i64 {
        debug_assert!(high > low);
        let span = (high - low) as u64;
        low + ((u128::from(self.next_u64()) * u128::from(span)) >> 64) as i64
    }

    /// Fisher-Yates, from the last element down (the same order on every platform).
    pub fn shuffle<T>(&mut self, items: &mut [T]) {
        for i in (1..items.len()).rev() {
            let j = (self.next_u64() % (i as u64 + 1)) as usize;
            items.swap(i, j);
        }
    }

    pub fn bernoulli(&mut self, p: f64) -> bool {
        self.unit() < p
    }

    /// A standard-normal draw (Box-Muller, one of the pair; two uniforms per call).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.unit().max(f64::MIN_POSITIVE);
        let u2 = self.unit();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_stream_and_streams_differ() {
        let a: Vec<u64> = (0..8).scan(Rng::new(1), |r, _| Some(r.next_u64())).collect();
        let b: Vec<u64> = (0..8).scan(Rng::new(1), |r, _| Some(r.next_u64())).collect();
        let c: Vec<u64> = (0..8).scan(Rng::new(2), |r, _| Some(r.next_u64())).collect();
        let d: Vec<u64> = (0..8).scan(Rng::derived(1, 1), |r, _| Some(r.next_u64())).collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }

    #[test]
    fn uniform_and_integers_stay_in_range_and_cover_it() {
        let mut r = Rng::new(9);
        let draws: Vec<i64> = (0..10_000).map(|_| r.integers(-3, 3)).collect();
        assert!(draws.iter().all(|&d| (-3..3).contains(&d)));
        for v in -3..3 {
            assert!(draws.contains(&v), "{v} never drawn");
        }
        let mean = (0..10_000).map(|_| r.uniform(-1.0, 1.0)).sum::<f64>() / 10_000.0;
        assert!(mean.abs() < 0.03, "{mean}");
    }

    #[test]
    fn a_shuffle_is_a_permutation_fixed_by_the_seed() {
        let mut a: Vec<u32> = (0..20).collect();
        let mut b = a.clone();
        Rng::new(5).shuffle(&mut a);
        Rng::new(5).shuffle(&mut b);
        assert_eq!(a, b);
        assert_ne!(a, (0..20).collect::<Vec<_>>());
        a.sort_unstable();
        assert_eq!(a, (0..20).collect::<Vec<_>>());
    }

    /// The published vectors: SplitMix64 from 0 (Vigna's reference), and xoshiro256** from the
    /// state [1, 2, 3, 4] (the test vector of `rand_xoshiro`); checked against an independent
    /// Python implementation of both.
    #[test]
    fn the_generators_match_their_reference_vectors() {
        let mut x = 0;
        assert_eq!(splitmix64(&mut x), 0xE220_A839_7B1D_CDAF);
        let mut r = Rng { state: [1, 2, 3, 4] };
        let first: Vec<u64> = (0..6).map(|_| r.next_u64()).collect();
        assert_eq!(
            first,
            [11520, 0, 1_509_978_240, 1_215_971_899_390_074_240, 1_216_172_134_540_287_360, 607_988_272_756_665_600]
        );
    }

    /// Golden values of the streams every simulation here is seeded from: a change to seeding,
    /// stream derivation or a distribution changes every study's numbers, and must show here.
    #[test]
    fn seeds_and_streams_give_the_same_numbers_as_ever() {
        let mut r = Rng::new(42);
        let first: Vec<u64> = (0..4).map(|_| r.next_u64()).collect();
        assert_eq!(
            first,
            [
                1_546_998_764_402_558_742,
                6_990_951_692_964_543_102,
                12_544_586_762_248_559_009,
                17_057_574_109_182_124_193
            ]
        );
        let mut d = Rng::derived(42, 7);
        let derived: Vec<u64> = (0..3).map(|_| d.next_u64()).collect();
        assert_eq!(derived, [16_732_980_149_798_131_320, 3_342_928_671_691_963_703, 2_594_451_982_308_863_121]);
        let mut u = Rng::new(42);
        assert_eq!([u.unit(), u.unit()], [0.083_862_971_059_882_16, 0.378_980_250_662_668_6]);
        let mut i = Rng::new(42);
        let ints: Vec<i64> = (0..8).map(|_| i.integers(-3, 3)).collect();
        assert_eq!(ints, [-3, -1, 1, 2, 2, 1, 1, 2]);
        // ln and cos come from the platform's libm, which IEEE 754 does not pin to the last
        // bit: a normal draw is checked to 1e-15, the integer streams above exactly.
        let normal = Rng::new(42).normal();
        assert!((normal - -1.613_223_751_384_916_1).abs() < 1e-15, "{normal}");
    }
}
