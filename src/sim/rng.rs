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

/// Outputs the env's draws can use: one episode takes at most eight
/// `random()` calls of two words each.
pub const EPISODE_WORDS: usize = 16;

/// Seeds [`SeedPrefix::for_each_batched`] computes together: 16 lanes of
/// 32 bits fill two AVX2 registers, whose multiply latency then overlaps.
pub const SEED_BATCH: usize = 16;

/// `init_genrand(s)`: MT19937's linear-congruential fill of the state.
const fn init_genrand(s: u32) -> [u32; N] {
    let mut mt = [0u32; N];
    mt[0] = s;
    let mut i = 1;
    while i < N {
        mt[i] = 1_812_433_253u32
            .wrapping_mul(mt[i - 1] ^ (mt[i - 1] >> 30))
            .wrapping_add(i as u32);
        i += 1;
    }
    mt
}

/// The state `init_by_array` starts from, the same for every key: computed
/// once by the compiler instead of on every seeding.
static INIT_19650218: [u32; N] = init_genrand(19_650_218);

/// The Mersenne Twister MT19937 with CPython's seeding and `random()`.
///
/// The state is twisted lazily: seeding twists only the first
/// [`EPISODE_WORDS`] words (an episode's draws need no more) and the rest
/// follow when the stream gets there. Twisting word `k` in place reads only
/// words `k`, `k + 1` and `k + 397` (mod 624), so finishing the pass later in
/// the same order computes exactly the words a full pass would.
#[derive(Clone)]
pub struct Mt19937 {
    mt: [u32; N],
    /// Next word to temper.
    idx: usize,
    /// Words `0..twisted` hold the current generation, `twisted..` the
    /// previous one (still to be twisted).
    twisted: usize,
}

impl Mt19937 {
    /// MT19937's `init_by_array`, which CPython uses for integer seeds.
    pub fn from_key(key: &[u32]) -> Self {
        let mut mt = INIT_19650218;
        let klen = key.len().max(1);
        // The previous word is carried in a register: the loops are one long
        // dependency chain, and reloading it from memory would lengthen
        // every link by a store-to-load forwarding.
        let mut prev = mt[0];
        let mut i = 1usize;
        let mut j = 0usize;
        for _ in 0..N.max(klen) {
            let add = key.get(j).copied().unwrap_or(0).wrapping_add(j as u32);
            prev = (mt[i] ^ (prev ^ (prev >> 30)).wrapping_mul(1_664_525)).wrapping_add(add);
            mt[i] = prev;
            i += 1;
            j += 1;
            if i >= N {
                mt[0] = prev;
                i = 1;
            }
            if j >= klen {
                j = 0;
            }
        }
        for _ in 0..N - 1 {
            prev =
                (mt[i] ^ (prev ^ (prev >> 30)).wrapping_mul(1_566_083_941)).wrapping_sub(i as u32);
            mt[i] = prev;
            i += 1;
            if i >= N {
                mt[0] = prev;
                i = 1;
            }
        }
        mt[0] = 0x8000_0000;
        let mut g = Mt19937 {
            mt,
            idx: 0,
            twisted: 0,
        };
        g.twist_to(EPISODE_WORDS);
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

    /// Twists words `twisted..end` of the current pass, in order.
    fn twist_to(&mut self, end: usize) {
        const UPPER: u32 = 0x8000_0000;
        const LOWER: u32 = 0x7fff_ffff;
        const MATRIX_A: u32 = 0x9908_b0df;
        for k in self.twisted..end {
            let next = if k + 1 == N { 0 } else { k + 1 };
            let far = if k + M >= N { k + M - N } else { k + M };
            let y = (self.mt[k] & UPPER) | (self.mt[next] & LOWER);
            let mag = if y & 1 == 1 { MATRIX_A } else { 0 };
            self.mt[k] = self.mt[far] ^ (y >> 1) ^ mag;
        }
        self.twisted = self.twisted.max(end);
    }

    /// The next tempered 32-bit output.
    #[inline]
    pub fn next_u32(&mut self) -> u32 {
        if self.idx >= self.twisted {
            if self.idx >= N {
                // A new pass over the whole state.
                self.idx = 0;
                self.twisted = 0;
            }
            self.twist_to(N);
        }
        let y = self.mt[self.idx];
        self.idx += 1;
        temper(y)
    }
}

/// MT19937's output tempering.
#[inline(always)]
fn temper(mut y: u32) -> u32 {
    y ^= y >> 11;
    y ^= (y << 7) & 0x9d2c_5680;
    y ^= (y << 15) & 0xefc6_0000;
    y ^= y >> 18;
    y
}

/// CPython's `random()` from two consecutive outputs: 53 bits in [0, 1).
#[inline(always)]
fn unit_f64(a: u32, b: u32) -> f64 {
    let a = (a >> 5) as f64;
    let b = (b >> 6) as f64;
    (a * 67_108_864.0 + b) * (1.0 / 9_007_199_254_740_992.0)
}

impl DrawSource for Mt19937 {
    fn random(&mut self) -> f64 {
        let a = self.next_u32();
        let b = self.next_u32();
        unit_f64(a, b)
    }
}

/// The first [`EPISODE_WORDS`] outputs of `Mt19937::python_seed(seed)`:
/// all an episode's draws need, computed ahead of the reset that uses them.
///
/// Seeding is one chain of ~1250 dependent multiply-xor steps, so one seed
/// at a time leaves the core mostly idle; [`SeedPrefix::batch`] runs `K`
/// seeds' chains side by side in vector registers, several times faster
/// per seed, with the same arithmetic per seed (bit-exact).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SeedPrefix {
    seed: u64,
    words: [u32; EPISODE_WORDS],
}

impl SeedPrefix {
    /// The prefix of one seed.
    pub fn new(seed: u64) -> Self {
        let mut g = Mt19937::python_seed(seed);
        SeedPrefix {
            seed,
            words: std::array::from_fn(|_| g.next_u32()),
        }
    }

    /// The prefixes of `K` seeds, computed together.
    pub fn batch<const K: usize>(seeds: &[u64; K]) -> [SeedPrefix; K] {
        let words = python_prefixes(seeds);
        std::array::from_fn(|l| SeedPrefix {
            seed: seeds[l],
            words: words[l],
        })
    }

    /// The prefixes of any number of seeds, as fast as the count allows:
    /// batches of [`SEED_BATCH`], the rest in one narrower (padded) batch or
    /// alone. Calls `f(i, prefix of seeds[i])` for every `i`, in order.
    pub fn for_each_batched(seeds: &[u64], mut f: impl FnMut(usize, SeedPrefix)) {
        fn padded<const K: usize>(seeds: &[u64], at: usize, f: &mut impl FnMut(usize, SeedPrefix)) {
            let last = seeds[seeds.len() - 1];
            let full: [u64; K] = std::array::from_fn(|l| seeds.get(l).copied().unwrap_or(last));
            for (l, p) in SeedPrefix::batch(&full)
                .into_iter()
                .take(seeds.len())
                .enumerate()
            {
                f(at + l, p);
            }
        }
        let mut at = 0;
        for c in seeds.chunks(SEED_BATCH) {
            // Measured per seed (one core): 0.37 µs in a batch of 16, 0.73
            // in 8, 1.4 in 4, 2.6 alone.
            match c.len() {
                9.. => padded::<SEED_BATCH>(c, at, &mut f),
                5..=8 => padded::<8>(c, at, &mut f),
                2..=4 => padded::<4>(c, at, &mut f),
                _ => f(at, SeedPrefix::new(c[0])),
            }
            at += c.len();
        }
    }

    /// The seed this is the prefix of.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// A draw source giving exactly `Mt19937::python_seed(seed)`'s stream:
    /// the stored words first, then (rarely needed) a seeded generator.
    pub fn draws(&self) -> PrefixDraws {
        PrefixDraws {
            prefix: *self,
            pos: 0,
            rest: None,
        }
    }
}

/// The stream of a [`SeedPrefix`], as a [`DrawSource`].
#[derive(Clone)]
pub struct PrefixDraws {
    prefix: SeedPrefix,
    pos: usize,
    rest: Option<Mt19937>,
}

impl PrefixDraws {
    /// The next tempered 32-bit output of the seed's stream.
    pub fn next_u32(&mut self) -> u32 {
        if let Some(&w) = self.prefix.words.get(self.pos) {
            self.pos += 1;
            return w;
        }
        let seed = self.prefix.seed;
        self.rest
            .get_or_insert_with(|| {
                let mut g = Mt19937::python_seed(seed);
                for _ in 0..EPISODE_WORDS {
                    g.next_u32();
                }
                g
            })
            .next_u32()
    }
}

impl DrawSource for PrefixDraws {
    fn random(&mut self) -> f64 {
        let a = self.next_u32();
        let b = self.next_u32();
        unit_f64(a, b)
    }
}

/// The first [`EPISODE_WORDS`] outputs of `python_seed(seeds[l])` for each
/// `l`, the `K` seedings interleaved.
fn python_prefixes<const K: usize>(seeds: &[u64; K]) -> [[u32; EPISODE_WORDS]; K] {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { python_prefixes_avx2(seeds) };
        }
    }
    python_prefixes_kernel(seeds)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn python_prefixes_avx2<const K: usize>(seeds: &[u64; K]) -> [[u32; EPISODE_WORDS]; K] {
    python_prefixes_kernel(seeds)
}

/// [`Mt19937::python_seed`] and the first words of its stream, written out
/// for `K` lanes: `init_by_array` with the key `[lo]` or `[lo, hi]` (the
/// same 624 first-loop iterations either way; the key word added at step
/// `t` is `key[t % len] + t % len`), then twisting and tempering only the
/// words the prefix needs (see [`Mt19937`]).
#[inline(always)]
fn python_prefixes_kernel<const K: usize>(seeds: &[u64; K]) -> [[u32; EPISODE_WORDS]; K] {
    // Per lane, the value added at even and odd first-loop steps.
    let mut add = [[0u32; K]; 2];
    for (l, &s) in seeds.iter().enumerate() {
        let (lo, hi) = (s as u32, (s >> 32) as u32);
        add[0][l] = lo;
        add[1][l] = if hi == 0 { lo } else { hi.wrapping_add(1) };
    }
    let mut mt = [[0u32; K]; N];
    let mut prev = [INIT_19650218[0]; K];
    // First loop, steps t = 0..623 write words 1..=623 (t = i - 1) ...
    for i in 1..N {
        let a = &add[(i - 1) & 1];
        let old = INIT_19650218[i];
        for l in 0..K {
            let p = prev[l];
            prev[l] = (old ^ (p ^ (p >> 30)).wrapping_mul(1_664_525)).wrapping_add(a[l]);
        }
        mt[i] = prev;
    }
    // ... then word 0 takes word 623 and step t = 623 (odd) rewrites word 1.
    for l in 0..K {
        let p = prev[l];
        prev[l] = (mt[1][l] ^ (p ^ (p >> 30)).wrapping_mul(1_664_525)).wrapping_add(add[1][l]);
    }
    mt[1] = prev;
    // Second loop: words 2..=623, then word 0 := word 623, then word 1.
    for i in (2..N).chain(std::iter::once(1)) {
        for l in 0..K {
            let p = prev[l];
            prev[l] =
                (mt[i][l] ^ (p ^ (p >> 30)).wrapping_mul(1_566_083_941)).wrapping_sub(i as u32);
        }
        mt[i] = prev;
    }
    mt[0] = [0x8000_0000; K];
    let mut out = [[0u32; EPISODE_WORDS]; K];
    for k in 0..EPISODE_WORDS {
        for l in 0..K {
            let y = (mt[k][l] & 0x8000_0000) | (mt[k + 1][l] & 0x7fff_ffff);
            let mag = if y & 1 == 1 { 0x9908_b0df } else { 0 };
            out[l][k] = temper(mt[k + M][l] ^ (y >> 1) ^ mag);
        }
    }
    out
}

/// The eight values one default episode draws, in draw order. Files record
/// them; replaying injects them instead of drawing.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeDraws {
    /// Start x \[px\].
    pub drone_x0: f64,
    /// Start y \[px\].
    pub drone_y0: f64,
    /// Start angle \[rad\].
    pub angle0: f64,
    /// Target x \[px\].
    pub target_x: f64,
    /// Target y \[px\].
    pub target_y: f64,
    /// Throw direction \[rad\].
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

    /// MT19937 as its reference code writes it: `init_genrand`, then
    /// `init_by_array` and full twists of all 624 words, nothing cached.
    struct Straight {
        mt: [u32; N],
        idx: usize,
    }

    impl Straight {
        fn from_key(key: &[u32]) -> Self {
            let mut mt = [0u32; N];
            mt[0] = 19_650_218;
            for i in 1..N {
                mt[i] = 1_812_433_253u32
                    .wrapping_mul(mt[i - 1] ^ (mt[i - 1] >> 30))
                    .wrapping_add(i as u32);
            }
            let (mut i, mut j) = (1usize, 0usize);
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
            Straight { mt, idx: N }
        }

        fn next_u32(&mut self) -> u32 {
            if self.idx >= N {
                for k in 0..N {
                    let y = (self.mt[k] & 0x8000_0000) | (self.mt[(k + 1) % N] & 0x7fff_ffff);
                    let mag = if y & 1 == 1 { 0x9908_b0df } else { 0 };
                    self.mt[k] = self.mt[(k + M) % N] ^ (y >> 1) ^ mag;
                }
                self.idx = 0;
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

    fn python_key(k: u64) -> Vec<u32> {
        let (lo, hi) = (k as u32, (k >> 32) as u32);
        if hi == 0 {
            vec![lo]
        } else {
            vec![lo, hi]
        }
    }

    #[test]
    fn the_init_state_constant_is_init_genrand() {
        let mut mt = [0u32; N];
        mt[0] = 19_650_218;
        for i in 1..N {
            mt[i] = 1_812_433_253u32
                .wrapping_mul(mt[i - 1] ^ (mt[i - 1] >> 30))
                .wrapping_add(i as u32);
        }
        assert_eq!(INIT_19650218, mt);
    }

    #[test]
    fn fast_seeding_equals_the_straightforward_path() {
        let large = [
            1u64 << 32,
            (1 << 32) + 5,
            u32::MAX as u64,
            u32::MAX as u64 + 1,
            0x0123_4567_89ab_cdef,
            1 << 40,
            (1 << 40) + 123_456,
            u64::MAX,
            u64::MAX - 1,
            0x8000_0000_0000_0000,
        ];
        for k in (0..10_000u64).chain(large) {
            let mut fast = Mt19937::python_seed(k);
            let mut slow = Straight::from_key(&python_key(k));
            // The episode draws, then across the lazily finished first pass.
            let n = if k % 97 == 0 || k >= 1 << 32 {
                2 * N + 7
            } else {
                40
            };
            for t in 0..n {
                assert_eq!(fast.next_u32(), slow.next_u32(), "seed {k}, output {t}");
            }
        }
    }

    #[test]
    fn fast_seeding_equals_the_straightforward_path_for_any_key_length() {
        for len in [0usize, 1, 2, 3, 7, 623, 624, 625, 1000] {
            let key: Vec<u32> = (0..len as u32)
                .map(|i| i.wrapping_mul(2_654_435_761) ^ 0x5bd1_e995)
                .collect();
            let mut fast = Mt19937::from_key(&key);
            let mut slow = Straight::from_key(&key);
            for t in 0..3 * N {
                assert_eq!(
                    fast.next_u32(),
                    slow.next_u32(),
                    "key length {len}, output {t}"
                );
            }
        }
    }

    #[test]
    fn a_clone_taken_mid_pass_continues_the_stream() {
        let mut g = Mt19937::python_seed(77);
        for _ in 0..5 {
            g.next_u32();
        }
        let mut h = g.clone();
        let mut slow = Straight::from_key(&[77]);
        for _ in 0..5 {
            slow.next_u32();
        }
        for _ in 0..N {
            let s = slow.next_u32();
            assert_eq!((g.next_u32(), h.next_u32()), (s, s));
        }
    }

    #[test]
    fn batched_prefixes_equal_the_straightforward_path() {
        fn check<const K: usize>(seeds: [u64; K]) {
            for p in SeedPrefix::batch(&seeds) {
                let mut slow = Straight::from_key(&python_key(p.seed()));
                let mut d = p.draws();
                // The stored words, then the generator behind them.
                for t in 0..EPISODE_WORDS + 2 * N {
                    assert_eq!(
                        d.next_u32(),
                        slow.next_u32(),
                        "seed {}, output {t}",
                        p.seed()
                    );
                }
                assert_eq!(p, SeedPrefix::new(p.seed()));
            }
        }
        check([0u64, 1, 2, 3, 4, 5, 6, 7]);
        check([
            u64::MAX,
            1 << 32,
            7,
            (1 << 32) + 7,
            u32::MAX as u64,
            99,
            0x0123_4567_89ab_cdef,
            8,
            9,
            10,
            11,
            12,
            13,
            14,
            15,
            16,
        ]);
        check([42u64]);
        check([5u64, 5, 5]);
        for base in (0..10_000u64).step_by(16) {
            let seeds: [u64; 16] = std::array::from_fn(|l| base + l as u64);
            for p in SeedPrefix::batch(&seeds) {
                assert_eq!(p, SeedPrefix::new(p.seed()));
            }
        }
        // The portable build agrees with the dispatched one.
        let seeds: [u64; 8] = std::array::from_fn(|l| (l as u64 * 977) | ((l as u64) << 33));
        assert_eq!(python_prefixes_kernel(&seeds), python_prefixes(&seeds));
    }

    #[test]
    fn for_each_batched_covers_every_count() {
        for n in 0..40u64 {
            let seeds: Vec<u64> = (0..n).map(|i| i * 7919 + (n << 36)).collect();
            let mut got = Vec::new();
            SeedPrefix::for_each_batched(&seeds, |i, p| got.push((i, p)));
            assert_eq!(got.len(), seeds.len());
            for (k, (i, p)) in got.into_iter().enumerate() {
                assert_eq!(i, k);
                assert_eq!(p, SeedPrefix::new(seeds[k]), "n {n}, seed {k}");
            }
        }
    }

    #[test]
    fn prefix_draws_are_python_random() {
        let mut d = SeedPrefix::new(0).draws();
        assert_eq!(d.random(), 0.8444218515250481);
        assert_eq!(d.random(), 0.7579544029403025);
        assert_eq!(d.random(), 0.420571580830845);
        let mut g = Mt19937::python_seed(0);
        let mut d = SeedPrefix::new(0).draws();
        for _ in 0..1000 {
            assert_eq!(d.random().to_bits(), g.random().to_bits());
        }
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
