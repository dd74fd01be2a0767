//! Deterministic random numbers (SplitMix64): every random choice of the model takes
//! an explicit seed, and trainer and runtime draw the same numbers from it.

/// SplitMix64: tiny, fast, statistically fine for sampling and initialization.
#[derive(Clone, Debug)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// A generator whose state starts at `seed`.
    pub fn new(seed: u64) -> Self {
        SplitMix64 { state: seed }
    }

    /// A stream derived from a seed and a label (tensor name, layer, step), so that
    /// draws do not depend on the order in which things are initialized.
    pub fn derived(seed: u64, label: &str) -> Self {
        // FNV-1a over the label, mixed with the seed.
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in label.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        let mut s = SplitMix64::new(seed ^ h.rotate_left(17));
        s.next_u64();
        s
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Moves on as `n` calls of [`SplitMix64::next_u64`] would (the state is a
    /// counter), without computing their outputs.
    pub fn skip(&mut self, n: u64) {
        self.state = self
            .state
            .wrapping_add(0x9e37_79b9_7f4a_7c15u64.wrapping_mul(n));
    }

    /// Uniform in [0, 1) with 53 bits.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in [0, n) (Lemire's multiply-shift; n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }
}

/// Samples `out.len()` distinct indices of `0..population` uniformly (partial
/// Fisher–Yates on `scratch`, which must hold `population` slots). No allocation.
/// The result is in draw order; callers that need it sorted sort it.
pub fn sample_without_replacement(
    seed: u64,
    population: usize,
    scratch: &mut [u32],
    out: &mut [u32],
) {
    let r = out.len();
    assert!(r <= population && scratch.len() >= population);
    let perm = &mut scratch[..population];
    for (i, p) in perm.iter_mut().enumerate() {
        *p = i as u32;
    }
    let mut rng = SplitMix64::new(seed);
    for i in 0..r {
        let j = i + rng.below(population - i);
        perm.swap(i, j);
        out[i] = perm[i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_is_distinct_seeded_and_covers_population() {
        let mut scratch = vec![0u32; 100];
        let mut a = vec![0u32; 25];
        let mut b = vec![0u32; 25];
        sample_without_replacement(7, 100, &mut scratch, &mut a);
        sample_without_replacement(7, 100, &mut scratch, &mut b);
        assert_eq!(a, b);
        let mut s = a.clone();
        s.sort();
        s.dedup();
        assert_eq!(s.len(), 25);
        assert!(s.iter().all(|&i| i < 100));
        sample_without_replacement(8, 100, &mut scratch, &mut b);
        assert_ne!(a, b);
        // Every index is reachable: over many seeds each appears.
        let mut seen = [false; 100];
        for seed in 0..200 {
            sample_without_replacement(seed, 100, &mut scratch, &mut a);
            for &i in &a {
                seen[i as usize] = true;
            }
        }
        assert!(seen.iter().all(|&x| x));
    }
}
