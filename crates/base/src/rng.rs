//! Seeded host-side randomness: every random process in motionkit draws from an explicit seed.
//!
//! Streams are keyed: an item (scene, clip, batch) draws from `Rng::derive(seed, item_key)`, so
//! what it gets does not depend on what else is processed in the same run.

use rand::{Rng as _, SeedableRng, rngs::StdRng};

/// A seeded generator with the few distributions motionkit needs.
pub struct Rng(StdRng);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(StdRng::seed_from_u64(seed))
    }
    /// Derive an independent stream (for example, one per scene) from this seed and a key.
    pub fn derive(seed: u64, key: u64) -> Self {
        // splitmix64 mixing of (seed, key)
        let mut z = seed ^ key.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        Self::new(z ^ (z >> 31))
    }
    /// The stream of the item named `name` (a scene or clip id): a stable 64-bit FNV-1a hash of
    /// the name as the key, so what an item draws depends on the seed and its id alone.
    pub fn for_item(seed: u64, name: &str) -> Self {
        let mut key = 0xcbf2_9ce4_8422_2325u64;
        for b in name.bytes() {
            key ^= b as u64;
            key = key.wrapping_mul(0x100_0000_01b3);
        }
        Self::derive(seed, key)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.0.random::<f64>()
    }
    /// Uniform integer in [lo, hi] inclusive.
    pub fn int(&mut self, lo: i64, hi: i64) -> i64 {
        self.0.random_range(lo..=hi)
    }
    /// One element of `items` (not empty), uniformly: one [`Self::int`] draw.
    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.int(0, items.len() as i64 - 1) as usize]
    }
    /// `count` uniform draws from `items` (not empty), with replacement.
    pub fn draws<T: Clone>(&mut self, items: &[T], count: usize) -> Vec<T> {
        (0..count).map(|_| self.pick(items).clone()).collect()
    }
    /// Bernoulli(p).
    pub fn bernoulli(&mut self, p: f64) -> bool {
        self.0.random::<f64>() < p
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.0.random::<f64>().max(1e-300);
        let u2 = self.0.random::<f64>();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
    /// A fresh u64 (for seeding sub-processes).
    pub fn next_u64(&mut self) -> u64 {
        self.0.random()
    }
    /// Fisher-Yates shuffle.
    pub fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.0.random_range(0..=i);
            v.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn same_seed_same_stream_and_normal_moments() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        let va: Vec<f64> = (0..1000).map(|_| a.normal()).collect();
        let vb: Vec<f64> = (0..1000).map(|_| b.normal()).collect();
        assert_eq!(va, vb);
        let mut c = Rng::new(8);
        assert_ne!(va[0], c.normal());
        let mut r = Rng::new(1);
        let xs: Vec<f64> = (0..20000).map(|_| r.normal()).collect();
        let m = xs.iter().sum::<f64>() / xs.len() as f64;
        let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!(m.abs() < 0.03 && (v - 1.0).abs() < 0.05, "mean {m} var {v}");
        assert_ne!(Rng::derive(1, 2).next_u64(), Rng::derive(1, 3).next_u64());
    }
}
