//! Int8 inference of a decision's 256 x 256 layers (AVX-512 VNNI `vpdpbusd`: 64
//! multiply-adds per instruction, twice bf16's, from half its bytes). Weights are quantised
//! per output column (symmetric, 127 steps), each activation row per row over its own range
//! (255 steps from its minimum): `x W ~= sw_j (s_i sum_k u_ik q_kj + min_i sum_k q_kj)` with
//! `x_ik ~= min_i + s_i u_ik` and `W_kj ~= sw_j q_kj`. Exploration decisions only; the
//! learner and the deterministic (evaluation) policy stay f32.

use crate::smallmm::PANEL;

/// Whether [`mm_i8`] runs here (AVX-512F, BW and VNNI).
pub(crate) fn has_vnni() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// A k x n layer in int8 for [`mm_i8`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PackedI8 {
    k: usize,
    n: usize,
    /// `[n / 64][k / 4][64]` words of four s8 weights (consecutive k, low byte first), the
    /// last panel and the k beyond the matrix zero: one register tile's stream contiguous.
    w: Vec<u32>,
    /// Per column: max_k |W_kj| / 127 (1 for an all-zero column).
    scale: Vec<f32>,
    /// Per column: sum_k q_kj, padded to whole panels.
    colsum: Vec<f32>,
    /// Scratch of `pack`: 1 / scale.
    inv: Vec<f32>,
}

impl PackedI8 {
    pub(crate) fn is_for(&self, k: usize, n: usize) -> bool {
        self.k == k && self.n == n && !self.w.is_empty()
    }

    /// Quantises row-major `w[k][n]` into `self`, reusing its buffers: an actor repacks four
    /// layers at every weight swap, so by vectors where the CPU has them. Weights that are
    /// not all finite leave it empty ([`PackedI8::is_for`] false): the f32 layer then runs
    /// and carries the NaN to the watchdog instead of a quantised, finite-looking action.
    pub(crate) fn pack(&mut self, w: &[f32], k: usize, n: usize) {
        self.pack_with(w, k, n, has_vnni());
    }

    /// [`PackedI8::pack`], by vectors only if `vector` (and the CPU has them).
    fn pack_with(&mut self, w: &[f32], k: usize, n: usize, vector: bool) {
        assert!(w.len() >= k * n, "pack_i8: shapes out of bounds");
        let (kq, panels) = (k.div_ceil(4), n.div_ceil(PANEL));
        self.k = k;
        self.n = n;
        self.scale.clear();
        self.scale.resize(n, 0.0);
        let finite = column_max_abs(&w[..k * n], n, &mut self.scale, vector);
        if !finite {
            self.w.clear();
            return;
        }
        let mut inv = std::mem::take(&mut self.inv);
        inv.clear();
        inv.resize(n, 0.0);
        for (s, i) in self.scale.iter_mut().zip(&mut inv) {
            *s = if *s > 0.0 { *s / 127.0 } else { 1.0 };
            *i = 1.0 / *s;
        }
        self.colsum.clear();
        self.colsum.resize(panels * PANEL, 0.0);
        self.w.clear();
        self.w.resize(panels * kq * PANEL, 0);
        #[cfg(target_arch = "x86_64")]
        if vector && has_vnni() && k.is_multiple_of(4) && n.is_multiple_of(16) {
            // SAFETY: has_vnni() checked AVX-512F/BW; the shapes are the buffers' own.
            unsafe { x86::pack(w, k, n, &inv, &mut self.w, &mut self.colsum) };
            self.inv = inv;
            return;
        }
        for p in 0..k {
            for j in 0..n {
                let q = (w[p * n + j] * inv[j])
                    .round_ties_even()
                    .clamp(-127.0, 127.0) as i32;
                self.colsum[j] += q as f32;
                let at = ((j / PANEL) * kq + p / 4) * PANEL + j % PANEL;
                self.w[at] |= u32::from(q as i8 as u8) << (8 * (p % 4));
            }
        }
        self.inv = inv;
    }
}

/// `scale[j] = max_k |W_kj|` of a row-major k x n matrix (`scale` zeroed), by vectors if
/// `vector` and the CPU has them; false if any weight is not finite.
fn column_max_abs(w: &[f32], n: usize, scale: &mut [f32], vector: bool) -> bool {
    #[cfg(target_arch = "x86_64")]
    if vector && has_vnni() && n.is_multiple_of(16) {
        // SAFETY: has_vnni() checked AVX-512F; the kernel asserts the shapes.
        return unsafe { x86::column_max_abs(w, n, scale) };
    }
    let _ = vector;
    if !w.iter().all(|x| x.is_finite()) {
        return false;
    }
    for row in w.chunks_exact(n) {
        for (m, &x) in scale.iter_mut().zip(row) {
            // Not f32::max: its NaN rule keeps this loop scalar (all finite, checked).
            *m = if x.abs() > *m { x.abs() } else { *m };
        }
    }
    true
}

/// `c[m][n] = a[m][k] @ W` with `W` from [`PackedI8::pack`]; `codes` and `rows` are scratch
/// (the rows' u8 codes and their (min, step)). Returns false (doing nothing) where
/// [`has_vnni`] is false.
pub(crate) fn mm_i8(
    c: &mut [f32],
    a: &[f32],
    w: &PackedI8,
    m: usize,
    codes: &mut Vec<u8>,
    rows: &mut Vec<f32>,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if has_vnni() {
        mm_i8_x86(c, a, w, m, codes, rows);
        return true;
    }
    let _ = (c, a, w, m, codes, rows);
    false
}

/// [`mm_i8`] where [`has_vnni`] holds.
#[cfg(target_arch = "x86_64")]
fn mm_i8_x86(
    c: &mut [f32],
    a: &[f32],
    w: &PackedI8,
    m: usize,
    codes: &mut Vec<u8>,
    rows: &mut Vec<f32>,
) {
    let (k, n) = (w.k, w.n);
    let kq = k.div_ceil(4);
    assert!(
        c.len() >= m * n && a.len() >= m * k && w.w.len() == n.div_ceil(PANEL) * kq * PANEL,
        "mm_i8: shapes out of bounds"
    );
    codes.clear();
    codes.resize(m * 4 * kq, 0);
    rows.clear();
    rows.resize(2 * m, 0.0);
    for r in 0..m {
        let x = &a[r * k..(r + 1) * k];
        // SAFETY (both calls): has_vnni() checked AVX-512F/BW; they stay inside x and out.
        let (lo, hi) = unsafe { x86::range(x) };
        let step = if hi > lo { (hi - lo) / 255.0 } else { 1.0 };
        rows[2 * r] = lo;
        rows[2 * r + 1] = step;
        let out = &mut codes[r * 4 * kq..r * 4 * kq + k];
        let inv = 1.0 / step;
        let done = unsafe { x86::codes(x, lo, inv, out) };
        for (o, &v) in out.iter_mut().zip(x).skip(done) {
            // As the vector part: times the reciprocal, to nearest even.
            *o = ((v - lo) * inv).round_ties_even().clamp(0.0, 255.0) as u8;
        }
    }
    // SAFETY: has_vnni() checked the CPU; the assert bounds every access.
    unsafe { x86::mm(c.as_mut_ptr(), codes.as_ptr(), rows.as_ptr(), w, m, kq, n) };
}

/// (min, max) of a row (the vector range's tail).
#[cfg(target_arch = "x86_64")]
fn range(x: &[f32]) -> (f32, f32) {
    x.iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        })
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::PackedI8;
    use crate::smallmm::{PANEL, Tile, tiles};

    const ROWS: usize = 4;
    const VECS: usize = 4;

    /// `scale[j] = max_k |W_kj|` of a row-major k x n matrix (n a multiple of 16), 16
    /// columns at a time; false (scale then undefined) if any weight is not finite. The
    /// repack at each weight swap did this element by element: ~30 us of its ~45 per layer.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn column_max_abs(w: &[f32], n: usize, scale: &mut [f32]) -> bool {
        assert!(n.is_multiple_of(16) && scale.len() >= n && w.len().is_multiple_of(n));
        let inf = _mm512_set1_ps(f32::INFINITY);
        let mut finite: u16 = 0xffff;
        for j in (0..n).step_by(16) {
            let mut m = _mm512_setzero_ps();
            for row in w.chunks_exact(n) {
                let a = _mm512_abs_ps(unsafe { _mm512_loadu_ps(row.as_ptr().add(j)) });
                // NaN and +-inf both fail |x| < inf.
                finite &= _mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, inf);
                m = _mm512_max_ps(m, a);
            }
            unsafe { _mm512_storeu_ps(scale.as_mut_ptr().add(j), m) };
        }
        finite == 0xffff
    }

    /// [`super::PackedI8::pack`] for k a multiple of 4 and n of 16: each quad of rows, 16
    /// columns at a time, rounded to nearest even, clamped to -127..=127, straight into the
    /// panel words, the column sums alongside.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn pack(
        w: &[f32],
        k: usize,
        n: usize,
        inv: &[f32],
        out: &mut [u32],
        colsum: &mut [f32],
    ) {
        let kq = k / 4;
        assert!(w.len() >= k * n && inv.len() >= n && out.len() >= n.div_ceil(PANEL) * kq * PANEL);
        let (lo, hi, byte) = (
            _mm512_set1_epi32(-127),
            _mm512_set1_epi32(127),
            _mm512_set1_epi32(0xff),
        );
        for j in (0..n).step_by(16) {
            let iv = unsafe { _mm512_loadu_ps(inv.as_ptr().add(j)) };
            let mut sum = _mm512_setzero_si512();
            for g in 0..kq {
                let mut word = _mm512_setzero_si512();
                for t in 0..4 {
                    let x = unsafe { _mm512_loadu_ps(w.as_ptr().add((4 * g + t) * n + j)) };
                    let q = _mm512_cvtps_epi32(_mm512_mul_ps(x, iv));
                    let q = _mm512_min_epi32(_mm512_max_epi32(q, lo), hi);
                    sum = _mm512_add_epi32(sum, q);
                    let b = _mm512_and_si512(q, byte);
                    word = _mm512_or_si512(
                        word,
                        _mm512_sllv_epi32(b, _mm512_set1_epi32(8 * t as i32)),
                    );
                }
                let at = ((j / PANEL) * kq + g) * PANEL + j % PANEL;
                unsafe { _mm512_storeu_si512(out.as_mut_ptr().add(at) as *mut __m512i, word) };
            }
            unsafe { _mm512_storeu_ps(colsum.as_mut_ptr().add(j), _mm512_cvtepi32_ps(sum)) };
        }
    }

    /// [`super::range`] 16 lanes at a time.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn range(x: &[f32]) -> (f32, f32) {
        let n = x.len() / 16 * 16;
        let (mut lo, mut hi) = (
            _mm512_set1_ps(f32::INFINITY),
            _mm512_set1_ps(f32::NEG_INFINITY),
        );
        for i in (0..n).step_by(16) {
            let v = unsafe { _mm512_loadu_ps(x.as_ptr().add(i)) };
            lo = _mm512_min_ps(lo, v);
            hi = _mm512_max_ps(hi, v);
        }
        let (l, h) = super::range(&x[n..]);
        (
            _mm512_reduce_min_ps(lo).min(l),
            _mm512_reduce_max_ps(hi).max(h),
        )
    }

    /// `out[i] = round((x[i] - lo) * inv)` saturated to u8, 16 at a time; returns how many
    /// it wrote (the caller does the tail the same way).
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn codes(x: &[f32], lo: f32, inv: f32, out: &mut [u8]) -> usize {
        let n = x.len().min(out.len()) / 16 * 16;
        let (l, s) = (_mm512_set1_ps(lo), _mm512_set1_ps(inv));
        for i in (0..n).step_by(16) {
            unsafe {
                let v = _mm512_mul_ps(_mm512_sub_ps(_mm512_loadu_ps(x.as_ptr().add(i)), l), s);
                // Round to nearest (the default mode), then unsigned saturation to 0..255.
                let q = _mm512_max_epi32(_mm512_cvtps_epi32(v), _mm512_setzero_si512());
                let b = _mm512_cvtusepi32_epi8(q);
                _mm_storeu_si128(out.as_mut_ptr().add(i) as *mut __m128i, b);
            }
        }
        n
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub(super) unsafe fn mm(
        c: *mut f32,
        codes: *const u8,
        rows: *const f32,
        w: &PackedI8,
        m: usize,
        kq: usize,
        n: usize,
    ) {
        let p = Panel {
            c,
            codes,
            rows,
            w: w.w.as_ptr(),
            scale: w.scale.as_ptr(),
            colsum: w.colsum.as_ptr(),
            kq,
            n,
        };
        // SAFETY: the caller checked every tile of m x n.
        unsafe { tiles::<_, ROWS, VECS>(&p, m, n) }
    }

    struct Panel {
        c: *mut f32,
        codes: *const u8,
        rows: *const f32,
        w: *const u32,
        scale: *const f32,
        colsum: *const f32,
        kq: usize,
        n: usize,
    }

    impl Tile<VECS> for Panel {
        #[inline]
        #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
        unsafe fn run<const R: usize>(&self, i: usize, j: usize, mask: &[u16; VECS]) {
            let (kq, ldc) = (self.kq, self.n);
            // This tile's panel: kq rows of 64 words, contiguous.
            let w = unsafe { self.w.add(j * kq) };
            let (a, c) = unsafe { (self.codes.add(i * 4 * kq), self.c.add(i * ldc + j)) };
            let mut t = [[_mm512_setzero_si512(); VECS]; R];
            for p in 0..kq {
                let wp = unsafe { w.add(p * PANEL) };
                let mut bv = [_mm512_setzero_si512(); VECS];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = unsafe { _mm512_loadu_si512(wp.add(16 * v) as *const __m512i) };
                }
                for (r, row) in t.iter_mut().enumerate() {
                    let q = unsafe { (a.add(r * 4 * kq + 4 * p) as *const i32).read_unaligned() };
                    let av = _mm512_set1_epi32(q);
                    for (x, bx) in row.iter_mut().zip(&bv) {
                        *x = _mm512_dpbusd_epi32(*x, av, *bx);
                    }
                }
            }
            for (r, row) in t.iter().enumerate() {
                let (lo, step) =
                    unsafe { (*self.rows.add(2 * (i + r)), *self.rows.add(2 * (i + r) + 1)) };
                let (lo, step) = (_mm512_set1_ps(lo), _mm512_set1_ps(step));
                for (v, x) in row.iter().enumerate() {
                    // colsum is padded to whole panels; scale and C are masked past n
                    // (wrapping_add: a fully masked vector's address may lie past the
                    // buffer, and is never touched).
                    let (sw, cs) = unsafe {
                        (
                            _mm512_maskz_loadu_ps(mask[v], self.scale.wrapping_add(j + 16 * v)),
                            _mm512_loadu_ps(self.colsum.add(j + 16 * v)),
                        )
                    };
                    let y = _mm512_fmadd_ps(_mm512_cvtepi32_ps(*x), step, _mm512_mul_ps(cs, lo));
                    unsafe {
                        _mm512_mask_storeu_ps(
                            c.wrapping_add(r * ldc + 16 * v),
                            mask[v],
                            _mm512_mul_ps(y, sw),
                        )
                    };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};

    #[test]
    fn int8_product_is_within_its_quantisation_of_the_exact_one() {
        if !super::has_vnni() {
            return; // the bf16 or f32 path runs there
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for &(m, k, n) in &[
            (16, 256, 256),
            (1, 256, 256),
            (5, 7, 70),
            (3, 256, 25),
            (9, 40, 64),
            (4, 32, 80),
        ] {
            // Activations far from 0 (a wrong column sum, times the row's minimum, shows),
            // small weights, one all-zero column.
            let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(1.0..3.0)).collect();
            let mut b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-0.1..0.1)).collect();
            for p in 0..k {
                b[p * n] = 0.0;
            }
            let mut packed = super::PackedI8::default();
            packed.pack(&b, k, n);
            assert!(packed.is_for(k, n));
            // The vector pack is the scalar one, byte for byte.
            let mut scalar = super::PackedI8::default();
            scalar.pack_with(&b, k, n, false);
            assert_eq!(packed, scalar, "{m}x{k}x{n}");
            let (mut codes, mut rows) = (Vec::new(), Vec::new());
            let mut got = vec![f32::NAN; m * n + 1];
            got[m * n] = 42.0;
            assert!(super::mm_i8(
                &mut got, &a, &packed, m, &mut codes, &mut rows
            ));
            assert_eq!(got[m * n], 42.0, "wrote past C");
            for i in 0..m {
                let row = &a[i * k..(i + 1) * k];
                let (lo, hi) = row
                    .iter()
                    .fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
                let s = (hi - lo) / 255.0;
                for j in 0..n {
                    let sw = (0..k).fold(0.0f32, |mx, p| mx.max(b[p * n + j].abs())) / 127.0;
                    let exact: f64 = (0..k).map(|p| row[p] as f64 * b[p * n + j] as f64).sum();
                    // Each product errs by at most |x| sw/2 + (|w| + sw/2) s/2.
                    let bound: f32 = (0..k)
                        .map(|p| {
                            row[p].abs() * sw / 2.0 + (b[p * n + j].abs() + sw / 2.0) * s / 2.0
                        })
                        .sum();
                    let g = got[i * n + j];
                    assert!(
                        (g as f64 - exact).abs() <= bound as f64 + 1e-5,
                        "{m}x{k}x{n} ({i}, {j}): {g} vs {exact} (bound {bound})"
                    );
                    if j == 0 {
                        assert_eq!(g, 0.0, "an all-zero column");
                    }
                }
            }
        }
    }

    #[test]
    fn weights_that_are_not_finite_are_not_quantised() {
        // By vectors (64 columns) and element by element (70), NaN and both infinities,
        // at the first and the last weight and inside.
        for n in [64, 70] {
            for vector in [true, false] {
                for (at, bad) in [
                    (100, f32::NAN),
                    (0, f32::INFINITY),
                    (64 * n - 1, -f32::INFINITY),
                ] {
                    let mut w = vec![0.01f32; 64 * n];
                    w[at] = bad;
                    let mut p = super::PackedI8::default();
                    p.pack_with(&w, 64, n, vector);
                    assert!(
                        !p.is_for(64, n),
                        "{bad} at {at} (n {n}, vector {vector}): the f32 layer must run"
                    );
                    w[at] = 0.02;
                    p.pack_with(&w, 64, n, vector);
                    assert!(p.is_for(64, n));
                }
            }
        }
    }
}
