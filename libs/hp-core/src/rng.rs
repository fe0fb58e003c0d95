//! A small deterministic PRNG shared by the stages that draw (synth, augment, the
//! visualize sample): every draw is a function of the seed, never of time or order.

/// A small deterministic PRNG (SplitMix64): every draw is a function of the seed.
#[derive(Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed ^ 0x9e37_79b9_7f4a_7c15)
    }

    /// A generator for one (seed, stream, index): independent of how many draws others made.
    pub fn derive(seed: u64, stream: u64, index: u64) -> Rng {
        let mut r = Rng::new(
            seed.wrapping_mul(0x100_0000_01b3) ^ stream.rotate_left(17) ^ index.rotate_left(41),
        );
        r.next_u64();
        r
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.f64()
    }

    pub fn pick<'a, T>(&mut self, xs: &'a [T]) -> &'a T {
        &xs[(self.next_u64() % xs.len() as u64) as usize]
    }

    /// An index drawn with the given (non-negative) weights.
    pub fn weighted(&mut self, w: &[f64]) -> usize {
        let total: f64 = w.iter().sum();
        let mut x = self.f64() * total;
        for (i, &wi) in w.iter().enumerate() {
            if x < wi {
                return i;
            }
            x -= wi;
        }
        w.len() - 1
    }
}

impl Rng {
    /// A generator keyed by bytes (an episode id, say) and two indices, through blake3:
    /// the same key gives the same stream on every machine and in every run.
    pub fn keyed(seed: u64, key: &[u8], a: u64, b: u64) -> Rng {
        let mut h = blake3::Hasher::new();
        h.update(&seed.to_le_bytes());
        h.update(&(key.len() as u64).to_le_bytes());
        h.update(key);
        h.update(&a.to_le_bytes());
        h.update(&b.to_le_bytes());
        let d = h.finalize();
        let mut s = [0u8; 8];
        s.copy_from_slice(&d.as_bytes()[..8]);
        Rng::new(u64::from_le_bytes(s))
    }
}
