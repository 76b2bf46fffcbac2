//! Fused candle custom ops with hand-written backward passes.
//!
//! - [`ln_silu`]: bias add + LayerNorm + SiLU in one pass (candle-nn's `LayerNorm` drops
//!   gradients on contiguous input, and three stock ops cost three passes and allocations).
//! - [`quantile_huber`]: the reward-scaled quantile Huber loss of the paper's critic-loss
//!   equation, with its gradient computed in the same pass as the loss.
//! - [`tanh_gaussian`]: reparameterised tanh-squashed Gaussian sample and its log-density.
//! - [`adam_step`] and [`polyak`]: in-place parameter updates, one pass each.
//!
//! Every backward is checked against finite differences in the tests below.

use std::sync::Mutex;

use candle_core::{
    CpuStorage, CustomOp2, CustomOp3, InplaceOp2, InplaceOp3, Layout, Shape, Tensor, bail,
};

use crate::simd::{self, multiversion};

type CResult<T> = candle_core::Result<T>;

/// LayerNorm epsilon, as PyTorch's default.
pub const LN_EPS: f32 = 1e-5;

fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> CResult<&'a [f32]> {
    let Some((a, b)) = l.contiguous_offsets() else {
        bail!("{what}: input must be contiguous")
    };
    Ok(&s.as_slice::<f32>()?[a..b])
}

fn dims2(l: &Layout, what: &str) -> CResult<(usize, usize)> {
    match l.dims() {
        [r, c] => Ok((*r, *c)),
        d => bail!("{what}: expected a 2-d tensor, got {d:?}"),
    }
}

// ---------------------------------------------------------------------------------------------
// LayerNorm + SiLU
// ---------------------------------------------------------------------------------------------

/// `silu(LayerNorm(x + b; gamma, beta))` row-wise, `x: [R, H]`, `p: [3, H]` = rows (b, gamma,
/// beta). Folding the linear bias into `p` saves a broadcast add and its backward.
pub fn ln_silu(x: &Tensor, p: &Tensor) -> CResult<Tensor> {
    x.apply_op2(p, LnSilu)
}

struct LnSilu;

/// Threads for row-parallel kernels: candle's count, 1 for small inputs (a rayon hand-off
/// costs more than ~64 rows of work).
fn row_threads(rows: usize) -> usize {
    if rows < 128 {
        1
    } else {
        crate::pair::kernel_threads().min(rows / 64).max(1)
    }
}

/// Backward of [`ln_silu`] on plain slices: writes dx, accumulates (db, dgamma, dbeta) into
/// `dp` (`[3, H]`). Rows are split across threads, each with its own `dp` partial.
pub fn ln_silu_bwd_slices(
    x: &[f32],
    p: &[f32],
    dout: &[f32],
    h: usize,
    dx: &mut [f32],
    dp: &mut [f32],
) {
    let rows = x.len() / h;
    let t = row_threads(rows);
    if t <= 1 {
        return ln_silu_bwd(x, p, dout, h, dx, dp);
    }
    let chunk = rows.div_ceil(t) * h;
    let mut partials = vec![vec![0.0f32; 3 * h]; t];
    rayon::scope(|sc| {
        for (((xc, gc), dxc), part) in x
            .chunks(chunk)
            .zip(dout.chunks(chunk))
            .zip(dx.chunks_mut(chunk))
            .zip(partials.iter_mut())
        {
            sc.spawn(move |_| ln_silu_bwd(xc, p, gc, h, dxc, part));
        }
    });
    for part in &partials {
        dp.iter_mut().zip(part).for_each(|(a, b)| *a += b);
    }
}

/// [`ln_silu`] on plain row-major slices, `x: [R, H]`, `p: [3, H]`; rows split across threads.
pub fn ln_silu_slices(x: &[f32], p: &[f32], h: usize, out: &mut [f32]) {
    let rows = x.len() / h;
    let t = row_threads(rows);
    if t <= 1 {
        return ln_silu_fwd(x, p, h, out);
    }
    let chunk = rows.div_ceil(t) * h;
    rayon::scope(|sc| {
        for (xc, oc) in x.chunks(chunk).zip(out.chunks_mut(chunk)) {
            sc.spawn(move |_| ln_silu_fwd(xc, p, h, oc));
        }
    });
}

// Reductions with 16 independent lanes: one accumulator is a serial dependency chain that the
// compiler may not reorder (no fast-math), which left these kernels latency-bound. Fixed-size
// chunks also let it drop every bounds check.

#[inline(always)]
fn sum16(v: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let mut it = v.chunks_exact(16);
    for c in &mut it {
        let c: &[f32; 16] = c.try_into().unwrap_or(&[0.0; 16]);
        for j in 0..16 {
            acc[j] += c[j];
        }
    }
    acc.iter().sum::<f32>() + it.remainder().iter().sum::<f32>()
}

#[inline(always)]
fn sumsq_dev16(v: &[f32], mean: f32) -> f32 {
    let mut acc = [0.0f32; 16];
    let mut it = v.chunks_exact(16);
    for c in &mut it {
        let c: &[f32; 16] = c.try_into().unwrap_or(&[0.0; 16]);
        for j in 0..16 {
            let d = c[j] - mean;
            acc[j] += d * d;
        }
    }
    let tail: f32 = it.remainder().iter().map(|x| (x - mean) * (x - mean)).sum();
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn dot16(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 16];
    let mut ia = a.chunks_exact(16);
    let mut ib = b.chunks_exact(16);
    for (ca, cb) in (&mut ia).zip(&mut ib) {
        let ca: &[f32; 16] = ca.try_into().unwrap_or(&[0.0; 16]);
        let cb: &[f32; 16] = cb.try_into().unwrap_or(&[0.0; 16]);
        for j in 0..16 {
            acc[j] += ca[j] * cb[j];
        }
    }
    let tail: f32 = ia
        .remainder()
        .iter()
        .zip(ib.remainder())
        .map(|(x, y)| x * y)
        .sum();
    acc.iter().sum::<f32>() + tail
}

multiversion! {
fn ln_silu_fwd(x: &[f32], p: &[f32], h: usize, out: &mut [f32]) {
    let (b, rest) = p.split_at(h);
    let (g, beta) = rest.split_at(h);
    let inv_h = 1.0 / h as f32;
    for (xr, or) in x.chunks_exact(h).zip(out.chunks_exact_mut(h)) {
        for ((o, x), b) in or.iter_mut().zip(xr).zip(b) {
            *o = x + b;
        }
        let mean = sum16(or) * inv_h;
        let var = sumsq_dev16(or, mean) * inv_h;
        let rstd = 1.0 / (var + LN_EPS).sqrt();
        for ((o, g), beta) in or.iter_mut().zip(g).zip(beta) {
            let y = ((*o - mean) * rstd).mul_add(*g, *beta);
            *o = y * simd::sigmoid(y);
        }
    }
}
}

multiversion! {
/// Writes dx into `dx` and accumulates (db, dgamma, dbeta) into `dp`.
fn ln_silu_bwd(x: &[f32], p: &[f32], dout: &[f32], h: usize, dx: &mut [f32], dp: &mut [f32]) {
    let (b, rest) = p.split_at(h);
    let (g, beta) = rest.split_at(h);
    let (db, rest) = dp.split_at_mut(h);
    let (dg, dbeta) = rest.split_at_mut(h);
    let inv_h = 1.0 / h as f32;
    let mut xhat = vec![0.0f32; h];
    for ((xr, dor), dxr) in x.chunks_exact(h).zip(dout.chunks_exact(h)).zip(dx.chunks_exact_mut(h)) {
        for ((xh, x), b) in xhat.iter_mut().zip(xr).zip(b) {
            *xh = x + b;
        }
        let mean = sum16(&xhat) * inv_h;
        let var = sumsq_dev16(&xhat, mean) * inv_h;
        let rstd = 1.0 / (var + LN_EPS).sqrt();
        // dxr holds dxhat first; the two row means follow from it.
        for (((((xh, d), dout), g), beta), (dg, dbeta)) in xhat
            .iter_mut()
            .zip(dxr.iter_mut())
            .zip(dor)
            .zip(g)
            .zip(beta)
            .zip(dg.iter_mut().zip(dbeta.iter_mut()))
        {
            let v = (*xh - mean) * rstd;
            *xh = v;
            let y = v.mul_add(*g, *beta);
            let s = simd::sigmoid(y);
            let dy = dout * s * y.mul_add(1.0 - s, 1.0);
            *dbeta += dy;
            *dg += dy * v;
            *d = dy * g;
        }
        let m1 = sum16(dxr) * inv_h;
        let m2 = dot16(dxr, &xhat) * inv_h;
        for ((d, xh), db) in dxr.iter_mut().zip(&xhat).zip(db.iter_mut()) {
            let v = rstd * xh.mul_add(-m2, *d - m1);
            *d = v;
            *db += v;
        }
    }
}
}

impl CustomOp2 for LnSilu {
    fn name(&self) -> &'static str {
        "ln-silu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let (r, h) = dims2(l1, "ln-silu x")?;
        if l2.dims() != [3, h] {
            bail!("ln-silu: params must be [3, {h}], got {:?}", l2.dims())
        }
        let x = slice(s1, l1, "ln-silu x")?;
        let p = slice(s2, l2, "ln-silu p")?;
        let mut out = vec![0.0f32; r * h];
        ln_silu_fwd(x, p, h, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((r, h))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        p: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let r = x.dim(0)?;
        let packed = x.apply_op3_no_bwd(p, &grad.contiguous()?, &LnSiluBwd)?;
        Ok((Some(packed.narrow(0, 0, r)?), Some(packed.narrow(0, r, 3)?)))
    }
}

/// Backward of [`LnSilu`]: output `[R + 3, H]` = dx rows then (db, dgamma, dbeta).
struct LnSiluBwd;

impl CustomOp3 for LnSiluBwd {
    fn name(&self) -> &'static str {
        "ln-silu-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let (r, h) = dims2(l1, "ln-silu-bwd x")?;
        let x = slice(s1, l1, "ln-silu-bwd x")?;
        let p = slice(s2, l2, "ln-silu-bwd p")?;
        let dout = slice(s3, l3, "ln-silu-bwd grad")?;
        let mut out = vec![0.0f32; (r + 3) * h];
        let (dx, dp) = out.split_at_mut(r * h);
        ln_silu_bwd(x, p, dout, h, dx, dp);
        Ok((CpuStorage::F32(out), Shape::from((r + 3, h))))
    }
}

// ---------------------------------------------------------------------------------------------
// Reward-scaled quantile Huber loss
// ---------------------------------------------------------------------------------------------

/// Critic loss of the paper's critic-loss equation, averaged over the batch too:
/// `1/(B M K J) sum_b sum_m sum_i sum_j |tau_i - 1[delta < 0]| L_H(delta)`,
/// `delta = y_j - z_i^m` (the TD-error equation), `L_H` the Huber loss with threshold `kappa`
/// (the paper sets `kappa = R`, the success reward). `z: [B, M*K]` holds the M critics'
/// K atoms side by side, `y: [B, J]` the truncated target atoms (no gradient flows into `y`).
/// The weight `|tau - 1[delta<0]|` is a constant, as in QR-DQN/TQC.
pub fn quantile_huber(z: &Tensor, y: &Tensor, k: usize, kappa: f32) -> CResult<Tensor> {
    z.apply_op2(
        y,
        QuantileHuber {
            k,
            kappa,
            grad: Mutex::new(None),
        },
    )
}

struct QuantileHuber {
    k: usize,
    kappa: f32,
    /// dLoss/dz, computed with the loss (same pass) and handed to `bwd`.
    grad: Mutex<Option<Vec<f32>>>,
}

multiversion! {
/// Returns the summed loss and writes the summed gradient (both unscaled). Vectorised over
/// the M*K predicted atoms (contiguous, with their taus) for each target atom y_j.
fn qh_kernel(z: &[f32], y: &[f32], mk: usize, j: usize, k: usize, kappa: f32, dz: &mut [f32]) -> f64 {
    let taus: Vec<f32> = (0..mk).map(|c| ((c % k) as f32 + 0.5) / k as f32).collect();
    let mut loss = vec![0.0f32; mk];
    let mut total = 0.0f64;
    for ((zr, yr), dr) in z.chunks_exact(mk).zip(y.chunks_exact(j)).zip(dz.chunks_exact_mut(mk)) {
        loss.iter_mut().for_each(|l| *l = 0.0);
        dr.iter_mut().for_each(|d| *d = 0.0);
        for &yj in yr {
            for (((&zi, &tau), d), l) in zr.iter().zip(&taus).zip(dr.iter_mut()).zip(loss.iter_mut()) {
                let delta = yj - zi;
                let w = if delta < 0.0 { 1.0 - tau } else { tau };
                let ad = delta.abs();
                let h = if ad <= kappa { 0.5 * delta * delta } else { kappa * (ad - 0.5 * kappa) };
                *l += w * h;
                // dL_H/d(delta) = clamp(delta, -kappa, kappa); d(delta)/dz = -1.
                *d -= w * delta.max(-kappa).min(kappa);
            }
        }
        total += loss.iter().map(|&l| l as f64).sum::<f64>();
    }
    total
}
}

impl CustomOp2 for QuantileHuber {
    fn name(&self) -> &'static str {
        "quantile-huber"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let (b, mk) = dims2(l1, "quantile-huber z")?;
        let (b2, j) = dims2(l2, "quantile-huber y")?;
        if b != b2 || self.k == 0 || mk % self.k != 0 || j == 0 {
            bail!(
                "quantile-huber: z {:?} / y {:?} / K {}",
                l1.dims(),
                l2.dims(),
                self.k
            )
        }
        let z = slice(s1, l1, "quantile-huber z")?;
        let y = slice(s2, l2, "quantile-huber y")?;
        let mut dz = vec![0.0f32; b * mk];
        let t = row_threads(b);
        let total = if t <= 1 {
            qh_kernel(z, y, mk, j, self.k, self.kappa, &mut dz)
        } else {
            let rows = b.div_ceil(t);
            let mut totals = vec![0.0f64; t];
            let (k, kappa) = (self.k, self.kappa);
            rayon::scope(|sc| {
                for (((zc, yc), dc), tot) in z
                    .chunks(rows * mk)
                    .zip(y.chunks(rows * j))
                    .zip(dz.chunks_mut(rows * mk))
                    .zip(totals.iter_mut())
                {
                    sc.spawn(move |_| *tot = qh_kernel(zc, yc, mk, j, k, kappa, dc));
                }
            });
            totals.iter().sum()
        };
        let n = (b * mk * j) as f32;
        dz.iter_mut().for_each(|d| *d /= n);
        *self
            .grad
            .lock()
            .map_err(|_| candle_core::Error::Msg("poisoned".into()))? = Some(dz);
        Ok((
            CpuStorage::F32(vec![(total / n as f64) as f32]),
            Shape::from(()),
        ))
    }

    fn bwd(
        &self,
        z: &Tensor,
        _y: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let g = grad.to_scalar::<f32>()?;
        let mut slot = self
            .grad
            .lock()
            .map_err(|_| candle_core::Error::Msg("poisoned".into()))?;
        let Some(mut dz) = slot.take() else {
            bail!("quantile-huber: backward ran twice")
        };
        if g != 1.0 {
            dz.iter_mut().for_each(|d| *d *= g);
        }
        Ok((Some(Tensor::from_vec(dz, z.shape(), z.device())?), None))
    }
}

// ---------------------------------------------------------------------------------------------
// Tanh-squashed Gaussian
// ---------------------------------------------------------------------------------------------

/// Bounds of the actor's log standard deviation (as SAC/TQC and the PyTorch peer).
pub const LOG_STD_MIN: f32 = -20.0;
pub const LOG_STD_MAX: f32 = 2.0;
const HALF_LN_2PI: f32 = 0.918_938_5;

/// Reparameterised sample of the tanh-Gaussian policy head. `out: [B, 2A]` = (mu, log_std),
/// `eps: [B, A]` standard normal noise. Returns `[B, A + 1]`: the action `a = tanh(mu +
/// std * eps)` then `log pi(a|s) = sum(-eps^2/2 - log_std - ln(2 pi)/2 - ln(1 - a^2 + 1e-6))`.
pub fn tanh_gaussian(out: &Tensor, eps: &Tensor) -> CResult<Tensor> {
    out.apply_op2(eps, TanhGaussian)
}

struct TanhGaussian;

impl CustomOp2 for TanhGaussian {
    fn name(&self) -> &'static str {
        "tanh-gaussian"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let (b, a2) = dims2(l1, "tanh-gaussian out")?;
        let (b2, a) = dims2(l2, "tanh-gaussian eps")?;
        if b != b2 || a2 != 2 * a {
            bail!("tanh-gaussian: out {:?} eps {:?}", l1.dims(), l2.dims())
        }
        let o = slice(s1, l1, "tanh-gaussian out")?;
        let e = slice(s2, l2, "tanh-gaussian eps")?;
        let mut res = vec![0.0f32; b * (a + 1)];
        for ((or, er), rr) in o
            .chunks_exact(a2)
            .zip(e.chunks_exact(a))
            .zip(res.chunks_exact_mut(a + 1))
        {
            let mut logp = 0.0f32;
            for i in 0..a {
                let ls = or[a + i].clamp(LOG_STD_MIN, LOG_STD_MAX);
                let act = (or[i] + ls.exp() * er[i]).tanh();
                rr[i] = act;
                logp += -0.5 * er[i] * er[i] - ls - HALF_LN_2PI - (1.0 - act * act + 1e-6).ln();
            }
            rr[a] = logp;
        }
        Ok((CpuStorage::F32(res), Shape::from((b, a + 1))))
    }

    fn bwd(
        &self,
        out: &Tensor,
        eps: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let (b, a) = eps.dims2()?;
        let o = out.flatten_all()?.to_vec1::<f32>()?;
        let e = eps.flatten_all()?.to_vec1::<f32>()?;
        let r = res.flatten_all()?.to_vec1::<f32>()?;
        let g = grad.flatten_all()?.to_vec1::<f32>()?;
        let mut d = vec![0.0f32; b * 2 * a];
        for row in 0..b {
            let (or, er) = (&o[row * 2 * a..], &e[row * a..]);
            let (rr, gr) = (&r[row * (a + 1)..], &g[row * (a + 1)..]);
            let dlogp = gr[a];
            for i in 0..a {
                let raw = or[a + i];
                let ls = raw.clamp(LOG_STD_MIN, LOG_STD_MAX);
                let act = rr[i];
                // logp's ln(1 - a^2 + 1e-6) term feeds back through a.
                let ga = gr[i] + dlogp * 2.0 * act / (1.0 - act * act + 1e-6);
                let gu = ga * (1.0 - act * act);
                d[row * 2 * a + i] = gu;
                let dls = gu * ls.exp() * er[i] - dlogp;
                let inside = (LOG_STD_MIN..=LOG_STD_MAX).contains(&raw);
                d[row * 2 * a + a + i] = if inside { dls } else { 0.0 };
            }
        }
        Ok((Some(Tensor::from_vec(d, out.shape(), out.device())?), None))
    }
}

// ---------------------------------------------------------------------------------------------
// In-place parameter updates
// ---------------------------------------------------------------------------------------------

/// Adam moments of one parameter tensor, kept outside candle so they can be checkpointed.
#[derive(Debug, Clone, PartialEq)]
pub struct Moments {
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl Moments {
    pub fn zeros(n: usize) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }
}

/// Adam hyper-parameters plus the bias corrections of the current step.
#[derive(Debug, Clone, Copy)]
pub struct AdamCoeffs {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// `1 - beta1^t` and `1 - beta2^t` for the step being taken.
    pub bc1: f32,
    pub bc2: f32,
}

multiversion! {
fn adam_kernel(w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: AdamCoeffs) {
    let step = c.lr / c.bc1;
    let inv_bc2 = 1.0 / c.bc2;
    for i in 0..w.len() {
        m[i] = c.beta1 * m[i] + (1.0 - c.beta1) * g[i];
        v[i] = c.beta2 * v[i] + (1.0 - c.beta2) * g[i] * g[i];
        w[i] -= step * m[i] / ((v[i] * inv_bc2).sqrt() + c.eps);
    }
}
}

struct AdamOp<'a> {
    state: std::cell::RefCell<&'a mut Moments>,
    c: AdamCoeffs,
}

impl InplaceOp2 for AdamOp<'_> {
    fn name(&self) -> &'static str {
        "adam"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<()> {
        let g = slice(s2, l2, "adam grad")?;
        adam_in_place(s1, l1, g, None, &self.state, self.c)
    }
}

/// The Adam step on the parameter in `s1` with the gradient `g0` (+ `g1`), after checking
/// that parameter, gradients and moments have one length.
fn adam_in_place(
    s1: &mut CpuStorage,
    l1: &Layout,
    g0: &[f32],
    g1: Option<&[f32]>,
    state: &std::cell::RefCell<&mut Moments>,
    c: AdamCoeffs,
) -> CResult<()> {
    let Some((a, b)) = l1.contiguous_offsets() else {
        bail!("adam: parameter must be contiguous")
    };
    let CpuStorage::F32(w) = s1 else {
        bail!("adam: parameter must be f32")
    };
    let w = &mut w[a..b];
    let mut st = state.borrow_mut();
    let Moments { m, v } = &mut **st;
    let g1_len = g1.map_or(g0.len(), <[f32]>::len);
    if [g0.len(), g1_len, m.len(), v.len()] != [w.len(); 4] {
        bail!(
            "adam: sizes differ (w {}, g {}, m {})",
            w.len(),
            g0.len(),
            m.len()
        )
    }
    match g1 {
        None => adam_kernel(w, g0, m, v, c),
        Some(g1) => adam_sum_kernel(w, g0, g1, m, v, c),
    }
    Ok(())
}

/// One Adam step (Kingma & Ba, as `torch.optim.Adam` without weight decay), in place.
pub fn adam_step(w: &Tensor, g: &Tensor, state: &mut Moments, c: AdamCoeffs) -> CResult<()> {
    let g = g.contiguous()?;
    w.inplace_op2(
        &g,
        &AdamOp {
            state: std::cell::RefCell::new(state),
            c,
        },
    )
}

multiversion! {
fn adam_sum_kernel(w: &mut [f32], g0: &[f32], g1: &[f32], m: &mut [f32], v: &mut [f32], c: AdamCoeffs) {
    let step = c.lr / c.bc1;
    let inv_bc2 = 1.0 / c.bc2;
    for i in 0..w.len() {
        let g = g0[i] + g1[i];
        m[i] = c.beta1 * m[i] + (1.0 - c.beta1) * g;
        v[i] = c.beta2 * v[i] + (1.0 - c.beta2) * g * g;
        w[i] -= step * m[i] / ((v[i] * inv_bc2).sqrt() + c.eps);
    }
}
}

struct AdamSumOp<'a> {
    state: std::cell::RefCell<&'a mut Moments>,
    c: AdamCoeffs,
}

impl InplaceOp3 for AdamSumOp<'_> {
    fn name(&self) -> &'static str {
        "adam-sum"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<()> {
        let g0 = slice(s2, l2, "adam grad")?;
        let g1 = slice(s3, l3, "adam grad")?;
        adam_in_place(s1, l1, g0, Some(g1), &self.state, self.c)
    }
}

/// [`adam_step`] with the gradient `g0 + g1` (two halves of a batch), summed in the same pass.
pub fn adam_step_sum(
    w: &Tensor,
    g0: &Tensor,
    g1: &Tensor,
    state: &mut Moments,
    c: AdamCoeffs,
) -> CResult<()> {
    let (g0, g1) = (g0.contiguous()?, g1.contiguous()?);
    w.inplace_op3(
        &g0,
        &g1,
        &AdamSumOp {
            state: std::cell::RefCell::new(state),
            c,
        },
    )
}

multiversion! {
fn polyak_kernel(t: &mut [f32], o: &[f32], tau: f32) {
    for (t, o) in t.iter_mut().zip(o) {
        *t += tau * (o - *t);
    }
}
}

struct PolyakOp(f32);

impl InplaceOp2 for PolyakOp {
    fn name(&self) -> &'static str {
        "polyak"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<()> {
        let Some((a, b)) = l1.contiguous_offsets() else {
            bail!("polyak: target must be contiguous")
        };
        let o = slice(s2, l2, "polyak online")?;
        let CpuStorage::F32(t) = s1 else {
            bail!("polyak: target must be f32")
        };
        let t = &mut t[a..b];
        if o.len() != t.len() {
            bail!("polyak: sizes differ")
        }
        polyak_kernel(t, o, self.0);
        Ok(())
    }
}

/// Polyak averaging `target <- target + tau (online - target)`, in place.
pub fn polyak(target: &Tensor, online: &Tensor, tau: f32) -> CResult<()> {
    target.inplace_op2(online, &PolyakOp(tau))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng};

    fn rand_vec(n: usize, scale: f32, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-scale..scale)).collect()
    }

    /// Compares the autograd gradient of `f(vars)` (a scalar) with central differences.
    fn check_grads(vars: &[Var], f: &dyn Fn() -> Tensor, tol: f32) {
        let loss = f();
        let grads = loss.backward().unwrap();
        for (vi, var) in vars.iter().enumerate() {
            let g = grads
                .get(var.as_tensor())
                .expect("no gradient")
                .flatten_all()
                .unwrap();
            let g = g.to_vec1::<f32>().unwrap();
            let base = var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let h = 1e-2f32;
            for i in (0..base.len()).step_by((base.len() / 17).max(1)) {
                let mut p = base.clone();
                p[i] += h;
                var.set(&Tensor::from_vec(p.clone(), var.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                let lp = f().to_scalar::<f32>().unwrap() as f64;
                p[i] -= 2.0 * h;
                var.set(&Tensor::from_vec(p, var.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                let lm = f().to_scalar::<f32>().unwrap() as f64;
                var.set(&Tensor::from_vec(base.clone(), var.shape(), &Device::Cpu).unwrap())
                    .unwrap();
                let fd = ((lp - lm) / (2.0 * h as f64)) as f32;
                let err = (fd - g[i]).abs() / (fd.abs().max(g[i].abs()).max(1e-2));
                assert!(
                    err < tol,
                    "var {vi} elem {i}: autograd {} vs finite diff {fd}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn ln_silu_forward_matches_stock_ops() {
        let x = Tensor::from_vec(rand_vec(4 * 8, 2.0, 1), (4, 8), &Device::Cpu).unwrap();
        let p = Tensor::from_vec(rand_vec(3 * 8, 1.0, 2), (3, 8), &Device::Cpu).unwrap();
        let fused = ln_silu(&x, &p).unwrap();
        let h = x.broadcast_add(&p.get(0).unwrap()).unwrap();
        let mean = h.mean_keepdim(1).unwrap();
        let c = h.broadcast_sub(&mean).unwrap();
        let var = c.sqr().unwrap().mean_keepdim(1).unwrap();
        let xhat = c
            .broadcast_div(&(var + LN_EPS as f64).unwrap().sqrt().unwrap())
            .unwrap();
        let y = xhat
            .broadcast_mul(&p.get(1).unwrap())
            .unwrap()
            .broadcast_add(&p.get(2).unwrap())
            .unwrap();
        let stock = candle_nn::ops::silu(&y).unwrap();
        let diff = (fused - stock).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
    }

    #[test]
    fn ln_silu_backward_matches_finite_differences() {
        let x = Var::from_vec(rand_vec(5 * 16, 2.0, 3), (5, 16), &Device::Cpu).unwrap();
        let mut pv = rand_vec(3 * 16, 0.5, 4);
        pv[16..32].iter_mut().for_each(|g| *g += 1.0);
        let p = Var::from_vec(pv, (3, 16), &Device::Cpu).unwrap();
        let w = Tensor::from_vec(rand_vec(5 * 16, 1.0, 5), (5, 16), &Device::Cpu).unwrap();
        let f = || {
            (ln_silu(x.as_tensor(), p.as_tensor()).unwrap() * &w)
                .unwrap()
                .sum_all()
                .unwrap()
        };
        check_grads(&[x.clone(), p.clone()], &f, 2e-2);
    }

    /// Hand-worked values: tau = 0.5 (K = 1), kappa = 1.
    #[test]
    fn quantile_huber_hand_values_both_sides_of_kappa_and_both_signs() {
        let cases: [(f32, f32, f32); 4] = [
            // (z, y, expected loss) with delta = y - z, weight 0.5 either sign.
            (0.0, 0.5, 0.5 * 0.5 * 0.25),   // delta 0.5 (quadratic)
            (0.0, -0.5, 0.5 * 0.5 * 0.25),  // delta -0.5 (quadratic)
            (0.0, 3.0, 0.5 * (3.0 - 0.5)),  // delta 3 (linear)
            (1.0, -3.0, 0.5 * (4.0 - 0.5)), // delta -4 (linear)
        ];
        for (z, y, want) in cases {
            let zt = Tensor::new(&[[z]], &Device::Cpu).unwrap();
            let yt = Tensor::new(&[[y]], &Device::Cpu).unwrap();
            let got = quantile_huber(&zt, &yt, 1, 1.0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!((got - want).abs() < 1e-6, "z {z} y {y}: {got} vs {want}");
        }
        // Asymmetric weights, K = 2 -> tau = (0.25, 0.75), kappa = 10, one target 2.0.
        // atom 0 at 1.0: delta 1 > 0, w = 0.25, L_H = 0.5 -> 0.125
        // atom 1 at 3.0: delta -1 < 0, w = 1 - 0.75 = 0.25, L_H = 0.5 -> 0.125
        // atom 0 at 30: delta -28, |delta| > kappa: w = 0.75, L_H = 10 (28 - 5) = 230 -> 172.5
        let zt = Tensor::new(&[[1.0f32, 3.0], [30.0, 2.0]], &Device::Cpu).unwrap();
        let yt = Tensor::new(&[[2.0f32], [2.0]], &Device::Cpu).unwrap();
        let got = quantile_huber(&zt, &yt, 2, 10.0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let want = (0.125 + 0.125 + 172.5 + 0.0) / 4.0;
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
    }

    #[test]
    fn quantile_huber_backward_matches_finite_differences() {
        // Spread wide enough that some deltas fall beyond kappa = 1.
        let z = Var::from_vec(rand_vec(3 * 8, 3.0, 6), (3, 8), &Device::Cpu).unwrap();
        let y = Tensor::from_vec(rand_vec(3 * 7, 3.0, 7), (3, 7), &Device::Cpu).unwrap();
        let f = || (quantile_huber(z.as_tensor(), &y, 4, 1.0).unwrap() * 3.0).unwrap();
        check_grads(std::slice::from_ref(&z), &f, 2e-2);
    }

    #[test]
    fn tanh_gaussian_backward_matches_finite_differences() {
        let out = Var::from_vec(rand_vec(4 * 6, 1.0, 8), (4, 6), &Device::Cpu).unwrap();
        let eps = Tensor::from_vec(rand_vec(4 * 3, 1.5, 9), (4, 3), &Device::Cpu).unwrap();
        let w = Tensor::from_vec(rand_vec(4 * 4, 1.0, 10), (4, 4), &Device::Cpu).unwrap();
        let f = || {
            (tanh_gaussian(out.as_tensor(), &eps).unwrap() * &w)
                .unwrap()
                .sum_all()
                .unwrap()
        };
        check_grads(std::slice::from_ref(&out), &f, 3e-2);
    }

    #[test]
    fn tanh_gaussian_log_density_matches_closed_form() {
        let out = Tensor::new(&[[0.3f32, -0.7]], &Device::Cpu).unwrap();
        let eps = Tensor::new(&[[0.4f32]], &Device::Cpu).unwrap();
        let r = tanh_gaussian(&out, &eps).unwrap().to_vec2::<f32>().unwrap();
        let std = (-0.7f32).exp();
        let a = (0.3 + std * 0.4f32).tanh();
        let lp = -0.08 + 0.7 - HALF_LN_2PI - (1.0 - a * a + 1e-6).ln();
        assert!((r[0][0] - a).abs() < 1e-6 && (r[0][1] - lp).abs() < 1e-5);
    }

    #[test]
    fn adam_matches_reference_formula() {
        let w = Var::from_vec(vec![1.0f32, -2.0], 2, &Device::Cpu).unwrap();
        let g = Tensor::new(&[0.5f32, -0.1], &Device::Cpu).unwrap();
        let mut st = Moments::zeros(2);
        let c = AdamCoeffs {
            lr: 0.1,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            bc1: 0.1,
            bc2: 0.001,
        };
        adam_step(w.as_tensor(), &g, &mut st, c).unwrap();
        // First step moves each weight by lr * sign(g).
        let got = w.as_tensor().to_vec1::<f32>().unwrap();
        assert!(
            (got[0] - 0.9).abs() < 1e-5 && (got[1] + 1.9).abs() < 1e-5,
            "{got:?}"
        );
        assert!((st.m[0] - 0.05).abs() < 1e-7 && (st.v[1] - 1e-5).abs() < 1e-9);
    }

    #[test]
    fn polyak_moves_target_by_tau() {
        let t = Var::from_vec(vec![0.0f32, 10.0], 2, &Device::Cpu).unwrap();
        let o = Tensor::new(&[1.0f32, 0.0], &Device::Cpu).unwrap();
        polyak(t.as_tensor(), &o, 0.005).unwrap();
        let got = t.as_tensor().to_vec1::<f32>().unwrap();
        assert!((got[0] - 0.005).abs() < 1e-7 && (got[1] - 9.95).abs() < 1e-6);
    }
}
