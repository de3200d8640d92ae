//! Random draws for the env: MT19937 seeded exactly like CPython's
//! `random.seed(k)`, so that seed `k` here gives the episode Python's
//! `random.seed(k)` gives the reference env, and injected draws for replaying
//! recorded files.

/// A source of the env's uniform draws, `random()` in [0, 1).
pub trait DrawSource {
    /// One 53-bit double in [0, 1), as Python's `random.random()`.
    fn random(&mut self) -> f64;

    /// `a + (b - a) * random()`, as Python's `random.uniform(a, b)`.
    fn uniform(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.random()
    }
}

const N: usize = 624;
const M: usize = 397;

/// The Mersenne Twister MT19937 with CPython's seeding and `random()`.
#[derive(Clone)]
pub struct Mt19937 {
    mt: [u32; N],
    idx: usize,
}

impl Mt19937 {
    fn init_genrand(s: u32) -> Self {
        let mut mt = [0u32; N];
        mt[0] = s;
        for i in 1..N {
            mt[i] = 1_812_433_253u32
                .wrapping_mul(mt[i - 1] ^ (mt[i - 1] >> 30))
                .wrapping_add(i as u32);
        }
        Mt19937 { mt, idx: N }
    }

    /// MT19937's `init_by_array`, which CPython uses for integer seeds.
    pub fn from_key(key: &[u32]) -> Self {
        let mut g = Self::init_genrand(19_650_218);
        let mt = &mut g.mt;
        let mut i = 1usize;
        let mut j = 0usize;
        let klen = key.len().max(1);
        for _ in 0..N.max(klen) {
            let prev = mt[i - 1] ^ (mt[i - 1] >> 30);
            mt[i] = (mt[i] ^ prev.wrapping_mul(1_664_525))
                .wrapping_add(*key.get(j).unwrap_or(&0))
                .wrapping_add(j as u32);
            i += 1;
            j += 1;
            if i >= N {
                mt[0] = mt[N - 1];
                i = 1;
            }
            if j >= klen {
                j = 0;
            }
        }
        for _ in 0..N - 1 {
            let prev = mt[i - 1] ^ (mt[i - 1] >> 30);
            mt[i] = (mt[i] ^ prev.wrapping_mul(1_566_083_941)).wrapping_sub(i as u32);
            i += 1;
            if i >= N {
                mt[0] = mt[N - 1];
                i = 1;
            }
        }
        mt[0] = 0x8000_0000;
        g
    }

    /// Seeded like Python's `random.seed(k)` for an integer `k >= 0`: the key
    /// is the 32-bit words of `k`, least significant first (`k = 0` → `[0]`).
    pub fn python_seed(k: u64) -> Self {
        let lo = k as u32;
        let hi = (k >> 32) as u32;
        if hi == 0 {
            Self::from_key(&[lo])
        } else {
            Self::from_key(&[lo, hi])
        }
    }

    fn twist(&mut self) {
        const UPPER: u32 = 0x8000_0000;
        const LOWER: u32 = 0x7fff_ffff;
        const MATRIX_A: u32 = 0x9908_b0df;
        for k in 0..N {
            let y = (self.mt[k] & UPPER) | (self.mt[(k + 1) % N] & LOWER);
            let mag = if y & 1 == 1 { MATRIX_A } else { 0 };
            self.mt[k] = self.mt[(k + M) % N] ^ (y >> 1) ^ mag;
        }
        self.idx = 0;
    }

    /// The next tempered 32-bit output.
    pub fn next_u32(&mut self) -> u32 {
        if self.idx >= N {
            self.twist();
        }
        let mut y = self.mt[self.idx];
        self.idx += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^= y >> 18;
        y
    }
}

impl DrawSource for Mt19937 {
    fn random(&mut self) -> f64 {
        let a = (self.next_u32() >> 5) as f64;
        let b = (self.next_u32() >> 6) as f64;
        (a * 67_108_864.0 + b) * (1.0 / 9_007_199_254_740_992.0)
    }
}

/// The eight values one default episode draws, in draw order. Files record
/// them; replaying injects them instead of drawing.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeDraws {
    /// Start x [px].
    pub drone_x0: f64,
    /// Start y [px].
    pub drone_y0: f64,
    /// Start angle [rad].
    pub angle0: f64,
    /// Target x [px].
    pub target_x: f64,
    /// Target y [px].
    pub target_y: f64,
    /// Throw direction [rad].
    pub throw_angle: f64,
    /// Throw force magnitude.
    pub throw_force: f64,
    /// Throw torque parameter ρ (torque = −80ρ).
    pub throw_rotation: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn python_seed_zero_check_values() {
        let mut g = Mt19937::python_seed(0);
        assert_eq!(g.random(), 0.8444218515250481);
        assert_eq!(g.random(), 0.7579544029403025);
        assert_eq!(g.random(), 0.420571580830845);
    }

    #[test]
    fn python_seed_large_uses_two_words() {
        // random.seed(2**32 + 5) differs from random.seed(5).
        let mut a = Mt19937::python_seed(5);
        let mut b = Mt19937::python_seed((1u64 << 32) + 5);
        assert_ne!(a.random(), b.random());
    }

    #[test]
    fn stream_survives_twist() {
        let mut g = Mt19937::python_seed(42);
        let mut last = 0.0;
        for _ in 0..2000 {
            let r = g.random();
            assert!((0.0..1.0).contains(&r));
            last = r;
        }
        assert!(last > 0.0);
    }
}
