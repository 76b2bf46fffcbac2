//! Inference kernels of an action decision (1–16 rows through 256-wide layers), row-major
//! throughout. `mm`: B (the layer's weights, [in][out]) read in place, 64 columns at a time
//! (32 for the narrow heads), while 4 (8) rows of C stay in 16 AVX-512 registers: as fast as
//! the `gemm` crate at 16 x 256 x 256 and 1.3–1.8x faster on a decision's 1-row and 25-column
//! products (measured 3.7 vs 5.0 us and 2.4 vs 4.4 us). `mm_bf16`: the same blocking on bf16
//! pairs (`vdpbf16ps`), 2x the f32 kernel. `ln_silu`: LayerNorm + SiLU in intrinsics.

/// `c[m][n] (+)= a[m][k] @ b[k][n]`, all row-major with row strides `lda`, `ldb`, `n`.
/// Returns false (and does nothing) when the CPU lacks both AVX-512F and AVX2 + FMA: the
/// caller falls back.
#[allow(clippy::too_many_arguments)]
pub(crate) fn mm(
    c: &mut [f32],
    acc: bool,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    m: usize,
    k: usize,
    n: usize,
) -> bool {
    if m == 0 || n == 0 {
        return true;
    }
    assert!(
        c.len() >= m * n
            && lda >= k
            && ldb >= n
            && a.len() >= (m - 1) * lda + k
            && (k == 0 || b.len() >= (k - 1) * ldb + n),
        "smallmm: shapes out of bounds"
    );
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU has AVX-512F; the assert bounds every access of the kernel.
        unsafe {
            x86::mm(
                c.as_mut_ptr(),
                acc,
                a.as_ptr(),
                lda,
                b.as_ptr(),
                ldb,
                m,
                k,
                n,
            )
        };
        return true;
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has AVX2 and FMA; the assert bounds every access of the kernel.
        unsafe {
            avx2::mm(
                c.as_mut_ptr(),
                acc,
                a.as_ptr(),
                lda,
                b.as_ptr(),
                ldb,
                m,
                k,
                n,
            )
        };
        return true;
    }
    let _ = (acc, k);
    false
}

/// [`mm`] on CPUs without AVX-512 (e.g. AMD Zen 2/3), with AVX2 + FMA: tiles of C (4 rows x
/// 16 columns, or 1 row x 64 for a single row) stay in registers over the whole k loop, B is
/// read in place. Unlike `gemm`, which allocates its packing buffer on every call, it
/// allocates nothing: the actor's decision stays allocation-free (actor/tests/alloc_free.rs).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// Lane masks of `V` vectors of 8 covering `width` columns (the last ones partly or not
    /// at all inside the matrix).
    #[target_feature(enable = "avx2")]
    fn masks<const V: usize>(width: usize) -> [__m256i; V] {
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let mut m = [_mm256_setzero_si256(); V];
        for (v, x) in m.iter_mut().enumerate() {
            let left = width.saturating_sub(8 * v).min(8) as i32;
            *x = _mm256_cmpgt_epi32(_mm256_set1_epi32(left), lanes);
        }
        m
    }

    /// `c[m][n] (+)= a[m][k] @ b[k][n]` (row strides `lda`, `ldb`, `n`).
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA, and the slices behind the pointers hold the matrices
    /// (`super::mm` asserts it).
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn mm(
        c: *mut f32,
        acc: bool,
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
        m: usize,
        k: usize,
        n: usize,
    ) {
        let t = Tiles {
            c,
            acc,
            a,
            lda,
            b,
            ldb,
            k,
            n,
        };
        if m == 1 {
            for j in (0..n).step_by(64) {
                unsafe { t.tile::<1, 8>(0, j) };
            }
            return;
        }
        // A 16-column strip of B (k x 64 bytes) stays in L1 across the row blocks.
        for j in (0..n).step_by(16) {
            let mut i = 0;
            while i + 4 <= m {
                unsafe { t.tile::<4, 2>(i, j) };
                i += 4;
            }
            match m - i {
                3 => unsafe { t.tile::<3, 2>(i, j) },
                2 => unsafe { t.tile::<2, 2>(i, j) },
                1 => unsafe { t.tile::<1, 2>(i, j) },
                _ => {}
            }
        }
    }

    struct Tiles {
        c: *mut f32,
        acc: bool,
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
        k: usize,
        n: usize,
    }

    impl Tiles {
        /// The tile of `R` rows from `i` and `8 V` columns from `j`: plain loads inside the
        /// matrix, masked ones at its right edge (slower on AMD).
        #[target_feature(enable = "avx2,fma")]
        unsafe fn tile<const R: usize, const V: usize>(&self, i: usize, j: usize) {
            if self.n - j >= 8 * V {
                unsafe { self.run::<R, V, false>(i, j) }
            } else {
                unsafe { self.run::<R, V, true>(i, j) }
            }
        }

        #[target_feature(enable = "avx2,fma")]
        unsafe fn run<const R: usize, const V: usize, const MASKED: bool>(
            &self,
            i: usize,
            j: usize,
        ) {
            let mask = masks::<V>(self.n - j);
            let load = |p: *const f32, m: __m256i| unsafe {
                if MASKED {
                    _mm256_maskload_ps(p, m)
                } else {
                    _mm256_loadu_ps(p)
                }
            };
            let mut t = [[_mm256_setzero_ps(); V]; R];
            if self.acc {
                for (r, row) in t.iter_mut().enumerate() {
                    for (v, x) in row.iter_mut().enumerate() {
                        *x = load(unsafe { self.c.add((i + r) * self.n + j + 8 * v) }, mask[v]);
                    }
                }
            }
            for p in 0..self.k {
                let bp = unsafe { self.b.add(p * self.ldb + j) };
                let mut bv = [_mm256_setzero_ps(); V];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = load(unsafe { bp.add(8 * v) }, mask[v]);
                }
                for (r, row) in t.iter_mut().enumerate() {
                    let av = unsafe { _mm256_broadcast_ss(&*self.a.add((i + r) * self.lda + p)) };
                    for (x, b) in row.iter_mut().zip(&bv) {
                        *x = _mm256_fmadd_ps(av, *b, *x);
                    }
                }
            }
            for (r, row) in t.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    let p = unsafe { self.c.add((i + r) * self.n + j + 8 * v) };
                    if MASKED {
                        unsafe { _mm256_maskstore_ps(p, mask[v], *x) };
                    } else {
                        unsafe { _mm256_storeu_ps(p, *x) };
                    }
                }
            }
        }
    }
}

/// AVX-512 lane masks of a panel `width` columns wide in `V` vectors of 16 (the last ones
/// partly or not at all inside the matrix).
#[cfg(target_arch = "x86_64")]
fn lane_masks<const V: usize>(width: usize) -> [u16; V] {
    std::array::from_fn(|v| {
        let left = width.saturating_sub(16 * v).min(16);
        ((1u32 << left) - 1) as u16
    })
}

/// One register tile of a kernel: `R` rows of C from row `i`, `V` vectors of 16 columns from
/// column `j` (lanes outside the matrix masked off).
#[cfg(target_arch = "x86_64")]
pub(crate) trait Tile<const V: usize> {
    /// SAFETY: rows `i..i + R` and the masked columns from `j` lie inside the kernel's shapes.
    unsafe fn run<const R: usize>(&self, i: usize, j: usize, mask: &[u16; V]);
}

/// Covers an m x n C with `ROWS` x 16`V` tiles (the last row and column ones smaller), one
/// walk for every kernel here.
///
/// SAFETY: `t` is valid for any tile inside m x n.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) unsafe fn tiles<T: Tile<V>, const ROWS: usize, const V: usize>(
    t: &T,
    m: usize,
    n: usize,
) {
    let mut j = 0;
    while j < n {
        let mask = lane_masks::<V>((n - j).min(16 * V));
        let mut i = 0;
        while i < m {
            // SAFETY (all arms): rows i..i + r and the masked columns from j are inside m x n.
            match (m - i).min(ROWS).min(8) {
                8 => unsafe { t.run::<8>(i, j, &mask) },
                7 => unsafe { t.run::<7>(i, j, &mask) },
                6 => unsafe { t.run::<6>(i, j, &mask) },
                5 => unsafe { t.run::<5>(i, j, &mask) },
                4 => unsafe { t.run::<4>(i, j, &mask) },
                3 => unsafe { t.run::<3>(i, j, &mask) },
                2 => unsafe { t.run::<2>(i, j, &mask) },
                _ => unsafe { t.run::<1>(i, j, &mask) },
            }
            i += ROWS;
        }
        j += 16 * V;
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn mm(
        c: *mut f32,
        acc: bool,
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
        m: usize,
        k: usize,
        n: usize,
    ) {
        let p = Panel {
            c,
            a,
            lda,
            b,
            ldb,
            k,
            n,
            acc,
        };
        // 16 accumulators either way: 4 rows x 64 columns for the wide layers, 8 rows x 32
        // columns for the narrow heads (atoms, action means), which waste less on masks.
        // SAFETY: the caller checked every tile of m x n.
        if n > 32 {
            unsafe { super::tiles::<_, 4, 4>(&p, m, n) }
        } else {
            unsafe { super::tiles::<_, 8, 2>(&p, m, n) }
        }
    }

    /// `c[m][n] (+)= a[m][k] @ b[k][n]`, row strides `lda`, `ldb`, `n`.
    struct Panel {
        c: *mut f32,
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
        k: usize,
        n: usize,
        acc: bool,
    }

    // Masked loads and stores take their addresses by wrapping_add: a fully masked vector's
    // may lie past the buffer, and is never touched.
    impl<const VECS: usize> super::Tile<VECS> for Panel {
        #[inline]
        #[target_feature(enable = "avx512f")]
        unsafe fn run<const R: usize>(&self, i: usize, j: usize, mask: &[u16; VECS]) {
            let (c, a, b) = unsafe {
                (
                    self.c.add(i * self.n + j),
                    self.a.add(i * self.lda),
                    self.b.add(j),
                )
            };
            let ldc = self.n;
            let mut t = [[_mm512_setzero_ps(); VECS]; R];
            if self.acc {
                for (r, row) in t.iter_mut().enumerate() {
                    for (v, x) in row.iter_mut().enumerate() {
                        *x = unsafe {
                            _mm512_maskz_loadu_ps(mask[v], c.wrapping_add(r * ldc + 16 * v))
                        };
                    }
                }
            }
            for p in 0..self.k {
                let bp = unsafe { b.add(p * self.ldb) };
                let mut bv = [_mm512_setzero_ps(); VECS];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = unsafe { _mm512_maskz_loadu_ps(mask[v], bp.wrapping_add(16 * v)) };
                }
                for (r, row) in t.iter_mut().enumerate() {
                    let av = _mm512_set1_ps(unsafe { *a.add(r * self.lda + p) });
                    for (x, bx) in row.iter_mut().zip(&bv) {
                        *x = _mm512_fmadd_ps(av, *bx, *x);
                    }
                }
            }
            for (r, row) in t.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    unsafe { _mm512_mask_storeu_ps(c.wrapping_add(r * ldc + 16 * v), mask[v], *x) };
                }
            }
        }
    }
}

/// Round-to-nearest-even f32 -> bf16 (finite inputs; weights and activations are checked
/// finite before they get here).
#[inline]
pub(crate) fn bf16(x: f32) -> u16 {
    let b = x.to_bits();
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// Columns of a bf16 panel: one register tile's width (4 vectors of 16).
pub(crate) const PANEL: usize = 64;

/// Words of [`pack_bf16_pairs`]'s output for a k x n matrix.
pub(crate) fn packed_len(k: usize, n: usize) -> usize {
    n.div_ceil(PANEL) * k.div_ceil(2) * PANEL
}

/// `w[k][n]` (row-major f32) as bf16 pairs along k (low half: even k; an odd k gets a zero
/// partner), the operand layout of AVX-512 BF16 `vdpbf16ps`, stored panel by panel:
/// `[n / 64][k / 2][64]` words, the last panel zero-padded. A panel is the stream one
/// register tile reads, so it lies contiguous in memory: weights evicted to DRAM between two
/// decisions (the actor's case) come back at the prefetchers' pace, not a page at a time.
pub(crate) fn pack_bf16_pairs(w: &[f32], k: usize, n: usize, out: &mut Vec<u32>) {
    assert!(w.len() >= k * n, "pack_bf16_pairs: shapes out of bounds");
    let kp = k.div_ceil(2);
    out.clear();
    out.resize(packed_len(k, n), 0);
    for (q, panel) in out.chunks_exact_mut(kp * PANEL).enumerate() {
        let (j0, width) = (q * PANEL, (n - q * PANEL).min(PANEL));
        for kk in 0..kp {
            let o = &mut panel[kk * PANEL..kk * PANEL + width];
            let row = |r: usize| &w[r * n + j0..r * n + j0 + width];
            let lo = row(2 * kk);
            let hi = (2 * kk + 1 < k).then(|| row(2 * kk + 1));
            // A weight swap repacks 2 x 64k values: by vectors where the CPU has them.
            #[cfg(target_arch = "x86_64")]
            let done = match hi {
                Some(hi) if has_bf16() && std::arch::is_x86_feature_detected!("avx512bw") => {
                    // SAFETY: features checked; the three slices have `width` values each.
                    unsafe { x86bf::interleave(lo, hi, o) }
                }
                _ => 0,
            };
            #[cfg(not(target_arch = "x86_64"))]
            let done = 0;
            for j in done..width {
                let h = hi.map_or(0, |h| bf16(h[j]));
                o[j] = u32::from(bf16(lo[j])) | (u32::from(h) << 16);
            }
        }
    }
}

/// Whether [`mm_bf16`] runs here (AVX-512F + AVX-512 BF16).
pub(crate) fn has_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// `c[m][n] = bf16(a[m][k]) @ w` with `w` from [`pack_bf16_pairs`], f32 accumulation:
/// twice the multiply-adds per instruction of the f32 kernel. `a_bf` is scratch for the
/// converted rows. Returns false (doing nothing) where [`has_bf16`] is false.
pub(crate) fn mm_bf16(
    c: &mut [f32],
    a: &[f32],
    w: &[u32],
    m: usize,
    k: usize,
    n: usize,
    a_bf: &mut Vec<u32>,
) -> bool {
    if !has_bf16() {
        return false;
    }
    let kp = k.div_ceil(2);
    assert!(
        c.len() >= m * n && a.len() >= m * k && w.len() >= packed_len(k, n),
        "mm_bf16: shapes out of bounds"
    );
    a_bf.clear();
    a_bf.resize(m * kp, 0);
    for r in 0..m {
        let row = &a[r * k..(r + 1) * k];
        let out = &mut a_bf[r * kp..(r + 1) * kp];
        // Whole 32-value blocks by `vcvtne2ps2bf16` (same rounding), the rest here.
        #[cfg(target_arch = "x86_64")]
        let done = if k.is_multiple_of(2) {
            // SAFETY: has_bf16() checked the CPU; the call stays inside row and out.
            unsafe { x86bf::convert(row, out) }
        } else {
            0
        };
        #[cfg(not(target_arch = "x86_64"))]
        let done = 0;
        for (kk, o) in out.iter_mut().enumerate().skip(done) {
            let lo = bf16(row[2 * kk]);
            let hi = if 2 * kk + 1 < k {
                bf16(row[2 * kk + 1])
            } else {
                0
            };
            *o = u32::from(lo) | (u32::from(hi) << 16);
        }
    }
    #[cfg(target_arch = "x86_64")]
    // SAFETY: has_bf16() checked the CPU; the assert bounds every access.
    unsafe {
        x86bf::mm(c.as_mut_ptr(), a_bf.as_ptr(), w.as_ptr(), m, kp, n)
    };
    true
}

#[cfg(target_arch = "x86_64")]
mod x86bf {
    use std::arch::x86_64::*;

    const ROWS: usize = 4;
    const VECS: usize = 4;

    /// Converts the leading 32-value blocks of `row` into bf16 pairs in `out`; returns how
    /// many words it wrote.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn convert(row: &[f32], out: &mut [u32]) -> usize {
        let blocks = (row.len() / 32).min(out.len() / 16);
        for i in 0..blocks {
            unsafe {
                let lo = _mm512_loadu_ps(row.as_ptr().add(32 * i));
                let hi = _mm512_loadu_ps(row.as_ptr().add(32 * i + 16));
                let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
                _mm512_storeu_si512(out.as_mut_ptr().add(16 * i) as *mut __m512i, v);
            }
        }
        16 * blocks
    }

    /// `out[j] = bf16(lo[j]) | bf16(hi[j]) << 16` for the leading multiple of 16; returns
    /// how many it wrote.
    #[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
    pub(super) unsafe fn interleave(lo: &[f32], hi: &[f32], out: &mut [u32]) -> usize {
        let n = lo.len().min(hi.len()).min(out.len()) / 16 * 16;
        // vcvtne2ps2bf16 gives [lo 0..16, hi 0..16]; this permutation pairs lane j of each.
        let idx: [i16; 32] = std::array::from_fn(|i| ((i % 2) * 16 + i / 2) as i16);
        let idx = unsafe { _mm512_loadu_si512(idx.as_ptr() as *const __m512i) };
        for j in (0..n).step_by(16) {
            unsafe {
                let l = _mm512_loadu_ps(lo.as_ptr().add(j));
                let h = _mm512_loadu_ps(hi.as_ptr().add(j));
                let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(h, l));
                let v = _mm512_permutexvar_epi16(idx, v);
                _mm512_storeu_si512(out.as_mut_ptr().add(j) as *mut __m512i, v);
            }
        }
        n
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn mm(
        c: *mut f32,
        a: *const u32,
        w: *const u32,
        m: usize,
        kp: usize,
        n: usize,
    ) {
        // SAFETY: the caller checked every tile of m x n.
        unsafe { super::tiles::<_, ROWS, VECS>(&Panel { c, a, w, kp, n }, m, n) }
    }

    /// `c[m][n] = a @ w` on bf16 pairs: `a` [m][kp] and `w` [n / 64][kp][64] words.
    struct Panel {
        c: *mut f32,
        a: *const u32,
        w: *const u32,
        kp: usize,
        n: usize,
    }

    impl super::Tile<VECS> for Panel {
        #[inline]
        #[target_feature(enable = "avx512f,avx512bf16")]
        unsafe fn run<const R: usize>(&self, i: usize, j: usize, mask: &[u16; VECS]) {
            let (kp, ldc) = (self.kp, self.n);
            let (c, a) = unsafe { (self.c.add(i * ldc + j), self.a.add(i * kp)) };
            // This tile's panel: kp rows of 64 words, contiguous.
            let w = unsafe { self.w.add(j * kp) };
            let mut t = [[_mm512_setzero_ps(); VECS]; R];
            for p in 0..kp {
                let wp = unsafe { w.add(p * super::PANEL) };
                let mut bv = [_mm512_setzero_si512(); VECS];
                for (v, x) in bv.iter_mut().enumerate() {
                    *x = unsafe { _mm512_maskz_loadu_epi32(mask[v], wp.add(16 * v) as *const i32) };
                }
                for (r, row) in t.iter_mut().enumerate() {
                    let av: __m512bh = unsafe {
                        std::mem::transmute(_mm512_set1_epi32(*a.add(r * kp + p) as i32))
                    };
                    for (x, bx) in row.iter_mut().zip(&bv) {
                        let b: __m512bh = unsafe { std::mem::transmute(*bx) };
                        *x = _mm512_dpbf16_ps(*x, av, b);
                    }
                }
            }
            for (r, row) in t.iter().enumerate() {
                for (v, x) in row.iter().enumerate() {
                    unsafe { _mm512_mask_storeu_ps(c.wrapping_add(r * ldc + 16 * v), mask[v], *x) };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};

    fn naive(c: &mut [f32], acc: bool, a: &[f32], b: &[f32], m: usize, k: usize, n: usize) {
        for i in 0..m {
            for j in 0..n {
                let mut s = if acc { c[i * n + j] as f64 } else { 0.0 };
                for p in 0..k {
                    s += a[i * k + p] as f64 * b[p * n + j] as f64;
                }
                c[i * n + j] = s as f32;
            }
        }
    }

    #[test]
    fn bf16_product_is_within_bf16_rounding_of_the_exact_one() {
        if !super::has_bf16() {
            return; // the f32 path runs there
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for &(m, k, n) in &[
            (16, 256, 256),
            (5, 7, 70),
            (1, 256, 16),
            (3, 256, 256),
            (2, 40, 20),
        ] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-0.1..0.1)).collect();
            let mut want = vec![0.0; m * n];
            naive(&mut want, false, &a, &b, m, k, n);
            let (mut packed, mut scratch) = (Vec::new(), Vec::new());
            super::pack_bf16_pairs(&b, k, n, &mut packed);
            let mut got = vec![f32::NAN; m * n + 1];
            got[m * n] = 42.0;
            assert!(super::mm_bf16(&mut got, &a, &packed, m, k, n, &mut scratch));
            assert_eq!(got[m * n], 42.0, "wrote past C");
            // Each product carries two bf16 roundings (< 2^-8 relative): bound the sum by
            // 2^-7 of the sum of |terms|.
            for i in 0..m {
                for j in 0..n {
                    let mag: f32 = (0..k).map(|p| (a[i * k + p] * b[p * n + j]).abs()).sum();
                    let (x, y) = (got[i * n + j], want[i * n + j]);
                    assert!(
                        (x - y).abs() <= mag / 128.0 + 1e-6,
                        "{m}x{k}x{n}: {x} vs {y}"
                    );
                }
            }
        }
        // The vector packing equals the scalar definition (k even and odd, n with a tail).
        for &(k, n) in &[(256, 256), (5, 37), (4, 16)] {
            let w: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let mut packed = Vec::new();
            super::pack_bf16_pairs(&w, k, n, &mut packed);
            let kp = k.div_ceil(2);
            assert_eq!(packed.len(), n.div_ceil(64) * kp * 64);
            for kk in 0..kp {
                for j in 0..n.div_ceil(64) * 64 {
                    let at = (j / 64 * kp + kk) * 64 + j % 64;
                    if j >= n {
                        assert_eq!(packed[at], 0, "padding, k {k} n {n} at ({kk}, {j})");
                        continue;
                    }
                    let hi = if 2 * kk + 1 < k {
                        super::bf16(w[(2 * kk + 1) * n + j])
                    } else {
                        0
                    };
                    let want = u32::from(super::bf16(w[2 * kk * n + j])) | (u32::from(hi) << 16);
                    assert_eq!(packed[at], want, "k {k} n {n} at ({kk}, {j})");
                }
            }
        }
        // Rounding to nearest even, not truncation.
        assert_eq!(
            super::bf16(1.0 + 3.0 / 256.0),
            super::bf16(1.0 + 4.0 / 256.0)
        );
        assert_eq!(f32::from_bits(u32::from(super::bf16(-2.5)) << 16), -2.5);
    }

    #[test]
    fn tanh_in_place_is_libm_tanh_within_1e_6() {
        for n in [1usize, 15, 16, 17, 96, 1000] {
            let x: Vec<f32> = (0..n).map(|i| -12.0 + 24.0 * i as f32 / n as f32).collect();
            let mut y = x.clone();
            super::tanh_in_place(&mut y);
            for (a, b) in x.iter().zip(&y) {
                assert!(
                    (a.tanh() - b).abs() <= 1e-6,
                    "tanh({a}): {b} vs {}",
                    a.tanh()
                );
            }
        }
        let mut tiny = [1e-8f32, -3e-5, 0.0];
        super::tanh_in_place(&mut tiny);
        assert!(tiny.iter().all(|t| t.abs() < 1e-4));
    }

    #[test]
    fn matches_the_naive_product_on_every_tail() {
        let avx2 = std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma");
        if !std::arch::is_x86_feature_detected!("avx512f") && !avx2 {
            return; // the caller's fallback (gemm) runs there; nothing of ours to check
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for &(m, k, n) in &[
            (1, 24, 256),
            (16, 256, 256),
            (17, 29, 25),
            (5, 256, 12),
            (3, 7, 65),
            (19, 256, 33),
            (9, 256, 25),
        ] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            for acc in [false, true] {
                let init: Vec<f32> = (0..m * n).map(|_| rng.random_range(-1.0..1.0)).collect();
                let (mut want, mut got) = (init.clone(), init.clone());
                // a guard value past the end must survive the masked stores
                got.push(42.0);
                naive(&mut want, acc, &a, &b, m, k, n);
                assert!(super::mm(&mut got, acc, &a, k, &b, n, m, k, n));
                assert_eq!(got[m * n], 42.0, "wrote past C ({m}x{k}x{n})");
                for (x, y) in got.iter().zip(&want) {
                    assert!(
                        (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                        "{m}x{k}x{n}: {x} vs {y}"
                    );
                }
            }
        }
    }
}

/// Inference `silu(LayerNorm(x + b; gamma, beta))` row-wise, `p = [b; gamma; beta]`, the same
/// math as `ops::ln_silu_slices` (two-pass variance, the Cephes `exp` polynomial) written
/// with AVX-512 intrinsics: `vscalefps` for 2^n and a Newton-refined `vrcp14ps` for the
/// sigmoid's division, about 3x the auto-vectorised kernel. Returns false (doing nothing)
/// without AVX-512F or when `h` is not a multiple of 16.
pub(crate) fn ln_silu(x: &[f32], p: &[f32], h: usize, out: &mut [f32]) -> bool {
    #[cfg(target_arch = "x86_64")]
    if h > 0 && h.is_multiple_of(16) && std::arch::is_x86_feature_detected!("avx512f") {
        assert!(p.len() >= 3 * h && out.len() >= x.len() && x.len().is_multiple_of(h));
        // SAFETY: AVX-512F checked; the assert bounds every row and parameter access.
        unsafe { x86ln::ln_silu(x, p, h, out) };
        return true;
    }
    let _ = (x, p, h, out);
    false
}

/// `v[i] = tanh(v[i])`: `1 - 2 / (e^{2x} + 1)` on the AVX-512 `exp` of [`ln_silu`] where the
/// CPU has it (within 1e-6 of libm's on the candidates' range), libm's otherwise. A
/// decision squashes its 16 candidates' 96 action values at once.
pub(crate) fn tanh_in_place(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: AVX-512F checked; the kernel stays inside v.
        unsafe { x86ln::tanh_in_place(v) };
        return;
    }
    for x in v {
        *x = x.tanh();
    }
}

#[cfg(target_arch = "x86_64")]
mod x86ln {
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn exp(x: __m512) -> __m512 {
        // The constants and steps of `simd::exp`.
        let x = _mm512_min_ps(
            _mm512_max_ps(x, _mm512_set1_ps(-87.0)),
            _mm512_set1_ps(88.0),
        );
        let t = _mm512_fmadd_ps(
            x,
            _mm512_set1_ps(std::f32::consts::LOG2_E),
            _mm512_set1_ps(0.5),
        );
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(t);
        let f = _mm512_fmadd_ps(n, _mm512_set1_ps(-0.693_359_4), x);
        let f = _mm512_fmadd_ps(n, _mm512_set1_ps(2.121_944_4e-4), f);
        let mut q = _mm512_set1_ps(1.987_569_1e-4);
        for c in [
            1.398_199_9e-3,
            8.333_452e-3,
            4.166_579_6e-2,
            1.666_666_5e-1,
            0.5,
        ] {
            q = _mm512_fmadd_ps(q, f, _mm512_set1_ps(c));
        }
        let e = _mm512_fmadd_ps(
            _mm512_mul_ps(q, f),
            f,
            _mm512_add_ps(f, _mm512_set1_ps(1.0)),
        );
        _mm512_scalef_ps(e, n)
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn tanh_in_place(v: &mut [f32]) {
        let (one, two) = (_mm512_set1_ps(1.0), _mm512_set1_ps(2.0));
        for c in v.chunks_mut(16) {
            let m = ((1u32 << c.len()) - 1) as u16;
            let x = unsafe { _mm512_maskz_loadu_ps(m, c.as_ptr()) };
            // exp clamps at 88: tanh saturates to +-1 long before 2x gets there.
            let e = exp(_mm512_mul_ps(x, two));
            let t = _mm512_sub_ps(one, _mm512_div_ps(two, _mm512_add_ps(e, one)));
            unsafe { _mm512_mask_storeu_ps(c.as_mut_ptr(), m, t) };
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn ln_silu(x: &[f32], p: &[f32], h: usize, out: &mut [f32]) {
        let (b, g, beta) = (p.as_ptr(), unsafe { p.as_ptr().add(h) }, unsafe {
            p.as_ptr().add(2 * h)
        });
        let inv_h = 1.0 / h as f32;
        let one = _mm512_set1_ps(1.0);
        for (xr, or) in x.chunks_exact(h).zip(out.chunks_exact_mut(h)) {
            let (xp, op) = (xr.as_ptr(), or.as_mut_ptr());
            let mut s = _mm512_setzero_ps();
            for j in (0..h).step_by(16) {
                unsafe {
                    let v = _mm512_add_ps(_mm512_loadu_ps(xp.add(j)), _mm512_loadu_ps(b.add(j)));
                    _mm512_storeu_ps(op.add(j), v);
                    s = _mm512_add_ps(s, v);
                }
            }
            let mean = _mm512_set1_ps(_mm512_reduce_add_ps(s) * inv_h);
            let mut q = _mm512_setzero_ps();
            for j in (0..h).step_by(16) {
                let d = _mm512_sub_ps(unsafe { _mm512_loadu_ps(op.add(j)) }, mean);
                q = _mm512_fmadd_ps(d, d, q);
            }
            let var = _mm512_reduce_add_ps(q) * inv_h;
            let rstd = _mm512_set1_ps(1.0 / (var + crate::ops::LN_EPS).sqrt());
            for j in (0..h).step_by(16) {
                unsafe {
                    let d = _mm512_sub_ps(_mm512_loadu_ps(op.add(j)), mean);
                    let y = _mm512_fmadd_ps(
                        _mm512_mul_ps(d, rstd),
                        _mm512_loadu_ps(g.add(j)),
                        _mm512_loadu_ps(beta.add(j)),
                    );
                    // sigmoid(y) = 1 / (1 + e^-y): rcp14 then one Newton step (~1e-8).
                    let den = _mm512_add_ps(one, exp(_mm512_sub_ps(_mm512_setzero_ps(), y)));
                    let r = _mm512_rcp14_ps(den);
                    let r = _mm512_fmadd_ps(r, _mm512_fnmadd_ps(den, r, one), r);
                    _mm512_storeu_ps(op.add(j), _mm512_mul_ps(y, r));
                }
            }
        }
    }
}

#[cfg(test)]
mod ln_tests {
    use rand::{Rng, SeedableRng};

    #[test]
    fn inference_ln_silu_matches_the_training_kernel() {
        let h = 256;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let x: Vec<f32> = (0..5 * h).map(|_| rng.random_range(-30.0..30.0)).collect();
        let p: Vec<f32> = (0..3 * h).map(|_| rng.random_range(-2.0..2.0)).collect();
        let mut want = vec![0.0; x.len()];
        crate::ops::ln_silu_slices(&x, &p, h, &mut want);
        let mut got = vec![f32::NAN; x.len()];
        if !super::ln_silu(&x, &p, h, &mut got) {
            return; // no AVX-512: the training kernel serves inference too
        }
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() <= 2e-6 * (1.0 + w.abs()), "{g} vs {w}");
        }
        assert!(
            !super::ln_silu(&x[..17], &p[..51], 17, &mut got),
            "h = 17 is refused"
        );
    }
}
