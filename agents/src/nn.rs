//! The paper's two-layer MLP (256 units, LayerNorm, SiLU): `x -> [Linear -> LayerNorm ->
//! SiLU] x 2 -> Linear`, the PyTorch peer's `mlp()`.
//!
//! All parameters of one MLP live in a single flat `Var` (`theta`), and the whole forward pass
//! is one candle custom op ([`MlpOp`]) with a hand-written backward: three gemm calls and two
//! fused LayerNorm+SiLU kernels each way, the activations saved for the backward pass, no
//! per-layer graph nodes. Stock candle spends most of this update in per-op allocations,
//! zero-filled matmul outputs and gradient accumulation; this does the same arithmetic.
//! `frozen` forwards (the critics inside the actor loss) return no parameter gradient and skip
//! computing it.
//!
//! `theta` layout, row-major: `w0 [in, H] | ln0 [3, H] | w1 [H, H] | ln1 [3, H] | w2 [H, out] |
//! b2 [out]`, where `lnX` rows are (linear bias, LayerNorm gamma, LayerNorm beta), the operand
//! of [`ops::ln_silu`]. [`MlpWeights`] is the same data as plain slices for inference.

use std::ops::Range;
use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp2, Device, Layout, Shape, Storage, Tensor, Var, bail};
use rand::Rng;

use crate::{Error, ops};

type CResult<T> = candle_core::Result<T>;

/// Shapes of one MLP and the offsets of its parameters in `theta`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MlpDims {
    pub inp: usize,
    pub hidden: usize,
    pub out: usize,
}

impl MlpDims {
    /// `(name, range, shape)` of each parameter block in `theta`.
    pub fn segments(&self) -> [(&'static str, Range<usize>, [usize; 2]); 6] {
        let (i, h, o) = (self.inp, self.hidden, self.out);
        let mut at = 0;
        let mut seg = |n: usize| {
            let r = at..at + n;
            at += n;
            r
        };
        [
            ("l0.w", seg(i * h), [i, h]),
            ("l0.ln", seg(3 * h), [3, h]),
            ("l1.w", seg(h * h), [h, h]),
            ("l1.ln", seg(3 * h), [3, h]),
            ("out.w", seg(h * o), [h, o]),
            ("out.b", seg(o), [1, o]),
        ]
    }

    pub fn len(&self) -> usize {
        let (i, h, o) = (self.inp, self.hidden, self.out);
        i * h + 3 * h + h * h + 3 * h + h * o + o
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One MLP of trainable parameters.
#[derive(Debug)]
pub struct Mlp {
    name: String,
    dims: MlpDims,
    theta: Var,
}

impl Mlp {
    /// PyTorch's default init: weights and biases U(-1/sqrt(fan_in), 1/sqrt(fan_in)),
    /// LayerNorm gamma 1, beta 0.
    pub fn new(
        name: &str,
        inp: usize,
        hidden: usize,
        out: usize,
        rng: &mut impl Rng,
    ) -> Result<Self, Error> {
        let dims = MlpDims { inp, hidden, out };
        let mut theta = Vec::with_capacity(dims.len());
        let mut lin = |theta: &mut Vec<f32>, i: usize, o: usize| -> Vec<f32> {
            let bound = 1.0 / (i as f32).sqrt();
            theta.extend((0..i * o).map(|_| rng.random_range(-bound..bound)));
            (0..o).map(|_| rng.random_range(-bound..bound)).collect()
        };
        let ln = |theta: &mut Vec<f32>, b: Vec<f32>| {
            let h = b.len();
            theta.extend(b);
            theta.extend(std::iter::repeat_n(1.0f32, h));
            theta.extend(std::iter::repeat_n(0.0f32, h));
        };
        let b0 = lin(&mut theta, inp, hidden);
        ln(&mut theta, b0);
        let b1 = lin(&mut theta, hidden, hidden);
        ln(&mut theta, b1);
        let b2 = lin(&mut theta, hidden, out);
        theta.extend(b2);
        Ok(Self {
            name: name.to_string(),
            dims,
            theta: Var::from_vec(theta, dims.len(), &Device::Cpu)?,
        })
    }

    pub fn dims(&self) -> MlpDims {
        self.dims
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// `x: [B, in] -> [B, out]`, gradients for `x` (when it is tracked) and `theta`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, Error> {
        Ok(x.apply_op2(self.theta.as_tensor(), MlpOp::new(self.dims, false))?)
    }

    /// As [`Mlp::forward`] but treating the parameters as constants: the backward pass
    /// computes only the gradient wrt `x` (the critics inside the actor loss).
    pub fn forward_frozen(&self, x: &Tensor) -> Result<Tensor, Error> {
        Ok(x.apply_op2(self.theta.as_tensor(), MlpOp::new(self.dims, true))?)
    }

    /// The trainable tensor with its checkpoint name.
    pub fn vars(&self) -> Vec<(String, &Var)> {
        vec![(format!("{}.theta", self.name), &self.theta)]
    }

    pub fn theta(&self) -> &Var {
        &self.theta
    }

    /// Copies every parameter of `other` (same shapes) into `self`.
    pub fn copy_from(&self, other: &Mlp) -> Result<(), Error> {
        if self.dims != other.dims {
            return Err(Error::Config(format!(
                "copy_from: {:?} vs {:?}",
                self.dims, other.dims
            )));
        }
        self.theta.set(&other.theta.as_tensor().copy()?)?;
        Ok(())
    }

    /// A copy under another checkpoint name, drawing nothing from the init RNG (so adding
    /// one leaves every other network's init, and the run's random course, as it was).
    pub fn duplicate(&self, name: &str) -> Result<Self, Error> {
        Ok(Self {
            name: name.to_string(),
            dims: self.dims,
            theta: Var::from_tensor(&self.theta.as_tensor().copy()?)?,
        })
    }

    /// A plain-slice copy for inference.
    pub fn snapshot(&self) -> Result<MlpWeights, Error> {
        MlpWeights::from_theta(self.dims, self.theta.as_tensor().to_vec1::<f32>()?)
    }

    /// Runs `f` on the parameters where they are (no copy): the learner writes them
    /// straight into its shared-memory weights sample.
    pub fn with_theta<T>(&self, f: impl FnOnce(&[f32]) -> T) -> Result<T, Error> {
        Ok(with_data(self.theta.as_tensor(), |s| Ok(f(s)))?)
    }
}

/// Inference-only copy of an [`Mlp`]: what the learner publishes and the actor runs.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpWeights {
    pub dims: MlpDims,
    pub theta: Vec<f32>,
}

impl MlpWeights {
    pub fn from_theta(dims: MlpDims, theta: Vec<f32>) -> Result<Self, Error> {
        if theta.len() != dims.len() {
            return Err(Error::Config(format!(
                "theta has {} values, {:?} needs {}",
                theta.len(),
                dims,
                dims.len()
            )));
        }
        Ok(Self { dims, theta })
    }

    /// `x: [rows, in]` -> `out: [rows, out]`, no allocation once `scratch` has grown.
    pub fn forward(&self, x: &[f32], rows: usize, scratch: &mut Scratch, out: &mut [f32]) {
        self.forward_with(x, rows, scratch, out, &HiddenCopy::F32, 0);
    }

    /// The hidden 256 x 256 layer in `precision` for [`MlpWeights::forward_with`] (reusing
    /// `out`'s buffers): f32 where the CPU lacks the instructions.
    pub fn hidden_copy(&self, precision: Precision, out: &mut HiddenCopy) {
        Self::hidden_copy_of(self.dims, &self.theta, precision, out);
    }

    /// [`MlpWeights::hidden_copy`] of the parameters `theta` of a network of shape `d`
    /// (a policy packs straight from a received weights blob).
    pub fn hidden_copy_of(d: MlpDims, theta: &[f32], precision: Precision, out: &mut HiddenCopy) {
        let w = &theta[d.segments()[2].1.clone()];
        // The previous copy's buffers, when of the same kind, are reused.
        *out = match (precision, std::mem::take(out)) {
            (Precision::Int8, old) if crate::smalli8::has_vnni() => {
                let mut p = match old {
                    HiddenCopy::Int8(p) => p,
                    _ => Default::default(),
                };
                p.pack(w, d.hidden, d.hidden);
                HiddenCopy::Int8(p)
            }
            (Precision::Int8 | Precision::Bf16, old) if crate::smallmm::has_bf16() => {
                let mut p = match old {
                    HiddenCopy::Bf16(p) => p,
                    _ => Vec::new(),
                };
                crate::smallmm::pack_bf16_pairs(w, d.hidden, d.hidden, &mut p);
                HiddenCopy::Bf16(p)
            }
            _ => HiddenCopy::F32,
        };
    }

    /// [`MlpWeights::forward`], with the hidden layer from [`MlpWeights::hidden_copy`], and
    /// the first `shared` inputs equal in every row (candidates of one observation): their
    /// part of the first layer is computed once.
    pub fn forward_with(
        &self,
        x: &[f32],
        rows: usize,
        scratch: &mut Scratch,
        out: &mut [f32],
        hidden: &HiddenCopy,
        shared: usize,
    ) {
        let d = self.dims;
        let h = d.hidden;
        let [w0, ln0, w1, ln1, w2, b2] = d.segments().map(|(_, r, _)| &self.theta[r]);
        scratch.a.resize(rows * h, 0.0);
        scratch.b.resize(rows * h, 0.0);
        let k0 = d.inp;
        if shared > 0 && shared < k0 && rows > 1 {
            // The shared inputs' part once, then each row's own (same sums, same order).
            let (first, rest) = scratch.a.split_at_mut(h);
            infer_mm(first, false, x, k0, &w0[..shared * h], 1, shared, h);
            for r in rest.chunks_exact_mut(h) {
                r.copy_from_slice(first);
            }
            let own = &x[shared..];
            infer_mm(
                &mut scratch.a,
                true,
                own,
                k0,
                &w0[shared * h..],
                rows,
                k0 - shared,
                h,
            );
        } else {
            infer_mm(&mut scratch.a, false, x, k0, w0, rows, k0, h);
        }
        infer_ln_silu(&scratch.a, ln0, h, &mut scratch.b);
        let done = match hidden {
            HiddenCopy::Int8(p) if p.is_for(h, h) => crate::smalli8::mm_i8(
                &mut scratch.a,
                &scratch.b,
                p,
                rows,
                &mut scratch.codes,
                &mut scratch.rows,
            ),
            HiddenCopy::Bf16(p) if p.len() == crate::smallmm::packed_len(h, h) => {
                crate::smallmm::mm_bf16(&mut scratch.a, &scratch.b, p, rows, h, h, &mut scratch.bf)
            }
            _ => false,
        };
        if !done {
            infer_mm(&mut scratch.a, false, &scratch.b, h, w1, rows, h, h);
        }
        infer_ln_silu(&scratch.a, ln1, h, &mut scratch.b);
        for r in out[..rows * d.out].chunks_exact_mut(d.out) {
            r.copy_from_slice(b2);
        }
        infer_mm(out, true, &scratch.b, h, w2, rows, h, d.out);
    }
}

/// LayerNorm + SiLU of inference: the AVX-512 kernel where it runs, the training one else.
fn infer_ln_silu(x: &[f32], p: &[f32], h: usize, out: &mut [f32]) {
    if !crate::smallmm::ln_silu(x, p, h, out) {
        ops::ln_silu_slices(x, p, h, out);
    }
}

/// Row-major `dst (+)= x[rows][k] @ w[k][n]` of inference (x's rows `lda` apart): the
/// register-blocked kernel where the CPU has AVX-512, `gemm` elsewhere.
#[allow(clippy::too_many_arguments)]
fn infer_mm(
    dst: &mut [f32],
    acc: bool,
    x: &[f32],
    lda: usize,
    w: &[f32],
    rows: usize,
    k: usize,
    n: usize,
) {
    if !crate::smallmm::mm(dst, acc, x, lda, w, n, rows, k, n) {
        mm(dst, acc, x, (lda, 1), w, (n, 1), rows, k, n, false);
    }
}

/// Reused activations of [`MlpWeights::forward`]; grows on demand, never shrinks.
#[derive(Debug, Default)]
pub struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
    bf: Vec<u32>,
    codes: Vec<u8>,
    rows: Vec<f32>,
}

/// Arithmetic of an exploration decision's hidden layers (`[agent] explore_precision`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    F32,
    /// AVX-512 BF16 `vdpbf16ps`, f32 accumulation.
    Bf16,
    /// AVX-512 VNNI `vpdpbusd` (`smalli8`), bf16 where the CPU lacks VNNI.
    #[default]
    Int8,
}

/// A hidden layer's copy in a [`Precision`] ([`MlpWeights::hidden_copy`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub enum HiddenCopy {
    /// The f32 weights themselves.
    #[default]
    F32,
    Bf16(Vec<u32>),
    Int8(crate::smalli8::PackedI8),
}

impl HiddenCopy {
    /// Whether forwards run this copy instead of the f32 hidden weights.
    pub fn is_reduced(&self) -> bool {
        !matches!(self, HiddenCopy::F32)
    }
}

/// `dst[m, n] (+)= a[m, k] @ b[k, n]` with `a`, `b` given as (row stride, column stride) so
/// transposes are free; `dst` row-major. `acc` adds to `dst` instead of overwriting it.
#[allow(clippy::too_many_arguments)]
fn mm(
    dst: &mut [f32],
    acc: bool,
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    b: &[f32],
    (b_rs, b_cs): (usize, usize),
    m: usize,
    k: usize,
    n: usize,
    parallel: bool,
) {
    let span =
        |rs: usize, cs: usize, r: usize, c: usize| (r.max(1) - 1) * rs + (c.max(1) - 1) * cs + 1;
    assert!(
        dst.len() >= m * n
            && a.len() >= span(a_rs, a_cs, m, k)
            && b.len() >= span(b_rs, b_cs, k, n)
    );
    let threads = if parallel {
        crate::pair::kernel_threads()
    } else {
        1
    };
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the asserts above bound every element the strided m x k, k x n and m x n views
    // touch; the three slices do not overlap (dst is a unique borrow).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            acc,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}

/// Activations saved by the forward pass for the backward pass. Their buffers come from and
/// go back to a per-thread pool, so steady-state updates neither allocate nor zero-fill them.
#[derive(Debug)]
struct Saved {
    h0: Vec<f32>,
    a0: Vec<f32>,
    h1: Vec<f32>,
    a1: Vec<f32>,
}

thread_local! {
    static POOL: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A buffer of length `n` whose contents are unspecified (callers overwrite all of it).
fn take_buf(n: usize) -> Vec<f32> {
    let reused = POOL.with(|p| {
        let mut p = p.borrow_mut();
        let i = p.iter().position(|v| v.capacity() >= n)?;
        Some(p.swap_remove(i))
    });
    let mut v = reused.unwrap_or_default();
    v.resize(n, 0.0);
    v
}

fn give_buf(v: Vec<f32>) {
    POOL.with(|p| {
        let mut p = p.borrow_mut();
        if p.len() < 64 {
            p.push(v);
        }
    });
}

impl Drop for Saved {
    fn drop(&mut self) {
        for v in [&mut self.h0, &mut self.a0, &mut self.h1, &mut self.a1] {
            give_buf(std::mem::take(v));
        }
    }
}

/// The whole MLP as one differentiable candle op: `(x [B, in], theta [P]) -> [B, out]`.
struct MlpOp {
    dims: MlpDims,
    frozen: bool,
    saved: Mutex<Option<Saved>>,
}

impl MlpOp {
    fn new(dims: MlpDims, frozen: bool) -> Self {
        Self {
            dims,
            frozen,
            saved: Mutex::new(None),
        }
    }
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> CResult<&'a [f32]> {
    let Some((a, b)) = l.contiguous_offsets() else {
        bail!("{what}: input must be contiguous")
    };
    Ok(&s.as_slice::<f32>()?[a..b])
}

/// Reads a contiguous f32 CPU tensor's data without copying it, for `f`.
fn with_data<T>(t: &Tensor, f: impl FnOnce(&[f32]) -> CResult<T>) -> CResult<T> {
    let t = t.contiguous()?;
    let (st, l) = t.storage_and_layout();
    match &*st {
        Storage::Cpu(c) => f(contiguous(c, l, "mlp")?),
        _ => bail!("mlp: CPU tensors only"),
    }
}

impl CustomOp2 for MlpOp {
    fn name(&self) -> &'static str {
        "mlp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let d = self.dims;
        let (rows, inp) = match l1.dims() {
            [r, c] => (*r, *c),
            other => bail!("mlp: x must be [B, in], got {other:?}"),
        };
        if inp != d.inp || l2.dims() != [d.len()] {
            bail!(
                "mlp: x {:?} / theta {:?} do not match {d:?}",
                l1.dims(),
                l2.dims()
            )
        }
        let x = contiguous(s1, l1, "mlp x")?;
        let th = contiguous(s2, l2, "mlp theta")?;
        let [w0, ln0, w1, ln1, w2, b2] = d.segments().map(|(_, r, _)| &th[r]);
        let h = d.hidden;
        let n = rows * h;
        let (mut h0, mut a0, mut h1, mut a1) = (take_buf(n), take_buf(n), take_buf(n), take_buf(n));
        mm(&mut h0, false, x, (inp, 1), w0, (h, 1), rows, inp, h, true);
        ops::ln_silu_slices(&h0, ln0, h, &mut a0);
        mm(&mut h1, false, &a0, (h, 1), w1, (h, 1), rows, h, h, true);
        ops::ln_silu_slices(&h1, ln1, h, &mut a1);
        let mut out: Vec<f32> = b2.iter().copied().cycle().take(rows * d.out).collect();
        mm(
            &mut out,
            true,
            &a1,
            (h, 1),
            w2,
            (d.out, 1),
            rows,
            h,
            d.out,
            true,
        );
        let mut saved = self
            .saved
            .lock()
            .map_err(|_| candle_core::Error::Msg("mlp: poisoned".into()))?;
        *saved = Some(Saved { h0, a0, h1, a1 });
        Ok((CpuStorage::F32(out), Shape::from((rows, d.out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        theta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let d = self.dims;
        let (rows, h, o) = (x.dim(0)?, d.hidden, d.out);
        let Some(sv) = self
            .saved
            .lock()
            .map_err(|_| candle_core::Error::Msg("mlp: poisoned".into()))?
            .take()
        else {
            bail!("mlp: backward ran twice")
        };
        let want_dx = x.track_op();
        let want_dtheta = !self.frozen;
        if !want_dx && !want_dtheta {
            return Ok((None, None));
        }
        let g = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        with_data(theta, |th| {
            let segs = d.segments();
            let [w0, ln0, w1, ln1, w2, _b2] = segs.clone().map(|(_, r, _)| &th[r]);
            let mut dth = if want_dtheta {
                vec![0.0f32; d.len()]
            } else {
                vec![]
            };
            let n = rows * h;
            // out = a1 @ w2 + b2
            if want_dtheta {
                let (dw2, db2) = (&segs[4].1, &segs[5].1);
                mm(
                    &mut dth[dw2.clone()],
                    false,
                    &sv.a1,
                    (1, h),
                    &g,
                    (o, 1),
                    h,
                    rows,
                    o,
                    true,
                );
                for r in g.chunks_exact(o) {
                    dth[db2.clone()]
                        .iter_mut()
                        .zip(r)
                        .for_each(|(a, b)| *a += b);
                }
            }
            let mut da = take_buf(n);
            mm(&mut da, false, &g, (o, 1), w2, (1, o), rows, o, h, true);
            // a1 = ln_silu(h1; ln1), h1 = a0 @ w1
            let mut dh = take_buf(n);
            let mut dln = vec![0.0f32; 3 * h];
            ops::ln_silu_bwd_slices(&sv.h1, ln1, &da, h, &mut dh, &mut dln);
            if want_dtheta {
                dth[segs[3].1.clone()].copy_from_slice(&dln);
                mm(
                    &mut dth[segs[2].1.clone()],
                    false,
                    &sv.a0,
                    (1, h),
                    &dh,
                    (h, 1),
                    h,
                    rows,
                    h,
                    true,
                );
            }
            mm(&mut da, false, &dh, (h, 1), w1, (1, h), rows, h, h, true);
            // a0 = ln_silu(h0; ln0), h0 = x @ w0
            dln.iter_mut().for_each(|v| *v = 0.0);
            ops::ln_silu_bwd_slices(&sv.h0, ln0, &da, h, &mut dh, &mut dln);
            let dx = if want_dx {
                let mut dx = vec![0.0f32; rows * d.inp];
                mm(
                    &mut dx,
                    false,
                    &dh,
                    (h, 1),
                    w0,
                    (1, h),
                    rows,
                    h,
                    d.inp,
                    true,
                );
                Some(Tensor::from_vec(dx, (rows, d.inp), x.device())?)
            } else {
                None
            };
            let dtheta = if want_dtheta {
                dth[segs[1].1.clone()].copy_from_slice(&dln);
                with_data(x, |xs| {
                    mm(
                        &mut dth[segs[0].1.clone()],
                        false,
                        xs,
                        (1, d.inp),
                        &dh,
                        (h, 1),
                        d.inp,
                        rows,
                        h,
                        true,
                    );
                    Ok(())
                })?;
                Some(Tensor::from_vec(dth, d.len(), theta.device())?)
            } else {
                None
            };
            drop(sv);
            give_buf(da);
            give_buf(dh);
            Ok((dx, dtheta))
        })
    }
}

/// Standard-normal noise into `dst`.
pub fn normal_fill(rng: &mut impl Rng, dst: &mut [f32]) {
    use rand_distr::{Distribution, StandardNormal};
    for d in dst {
        *d = StandardNormal.sample(rng);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The same MLP from stock candle ops (matmul, broadcast add, LayerNorm by hand, SiLU).
    fn reference(m: &Mlp, x: &Tensor) -> Tensor {
        let d = m.dims();
        let th = m.theta().as_tensor();
        let seg = |i: usize| {
            let (_, r, s) = d.segments()[i].clone();
            th.narrow(0, r.start, r.len())
                .unwrap()
                .reshape((s[0], s[1]))
                .unwrap()
        };
        let ln_silu = |h: &Tensor, p: &Tensor| {
            let h = h.broadcast_add(&p.get(0).unwrap()).unwrap();
            let mean = h.mean_keepdim(1).unwrap();
            let c = h.broadcast_sub(&mean).unwrap();
            let var = c.sqr().unwrap().mean_keepdim(1).unwrap();
            let xh = c
                .broadcast_div(&(var + ops::LN_EPS as f64).unwrap().sqrt().unwrap())
                .unwrap();
            let y = xh
                .broadcast_mul(&p.get(1).unwrap())
                .unwrap()
                .broadcast_add(&p.get(2).unwrap())
                .unwrap();
            candle_nn::ops::silu(&y).unwrap()
        };
        let a0 = ln_silu(&x.matmul(&seg(0)).unwrap(), &seg(1));
        let a1 = ln_silu(&a0.matmul(&seg(2)).unwrap(), &seg(3));
        a1.matmul(&seg(4)).unwrap().broadcast_add(&seg(5)).unwrap()
    }

    #[test]
    fn fused_mlp_matches_stock_candle_forward_and_gradients() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let m = Mlp::new("q", 7, 16, 5, &mut rng).unwrap();
        // Non-trivial LayerNorm parameters so their gradients are exercised.
        let mut th = m.theta().as_tensor().to_vec1::<f32>().unwrap();
        th.iter_mut()
            .for_each(|v| *v += rng.random_range(-0.3..0.3));
        m.theta()
            .set(&Tensor::from_vec(th, m.dims().len(), &Device::Cpu).unwrap())
            .unwrap();
        let mut xv = vec![0.0f32; 4 * 7];
        normal_fill(&mut rng, &mut xv);
        let x = Var::from_vec(xv, (4, 7), &Device::Cpu).unwrap();
        let w = Tensor::from_vec(
            (0..20).map(|i| i as f32 / 10.0 - 1.0).collect(),
            (4, 5),
            &Device::Cpu,
        )
        .unwrap();
        let fused = m.forward(x.as_tensor()).unwrap();
        let stock = reference(&m, x.as_tensor());
        let diff = (&fused - &stock)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-4, "forward differs by {diff}");
        let gf = (fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gs = (stock * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for t in [x.as_tensor(), m.theta().as_tensor()] {
            let a = gf
                .get(t)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let b = gs
                .get(t)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            for (i, (p, q)) in a.iter().zip(&b).enumerate() {
                assert!(
                    (p - q).abs() < 1e-4 * (1.0 + q.abs()),
                    "grad {i}: fused {p} vs stock {q}"
                );
            }
        }
        // Frozen: gradient for x only, the same values.
        let ff = m.forward_frozen(x.as_tensor()).unwrap();
        let g = (ff * &w).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(m.theta().as_tensor()).is_none());
        let a = g
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let b = gs
            .get(x.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            a.iter()
                .zip(&b)
                .all(|(p, q)| (p - q).abs() < 1e-4 * (1.0 + q.abs()))
        );
    }

    #[test]
    fn fused_mlp_backward_matches_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let m = Mlp::new("q", 3, 8, 2, &mut rng).unwrap();
        let x = Tensor::from_vec(
            vec![0.3f32, -1.2, 0.8, 1.5, 0.1, -0.4],
            (2, 3),
            &Device::Cpu,
        )
        .unwrap();
        let loss = |m: &Mlp| m.forward(&x).unwrap().sqr().unwrap().sum_all().unwrap();
        let g = loss(&m).backward().unwrap();
        let g = g
            .get(m.theta().as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let base = m.theta().as_tensor().to_vec1::<f32>().unwrap();
        for i in (0..base.len()).step_by(7) {
            let eval = |delta: f32| {
                let mut p = base.clone();
                p[i] += delta;
                m.theta()
                    .set(&Tensor::from_vec(p, base.len(), &Device::Cpu).unwrap())
                    .unwrap();
                loss(&m).to_scalar::<f32>().unwrap() as f64
            };
            let fd = ((eval(1e-2) - eval(-1e-2)) / 2e-2) as f32;
            let err = (fd - g[i]).abs() / fd.abs().max(g[i].abs()).max(1e-2);
            assert!(
                err < 3e-2,
                "theta[{i}]: backward {} vs finite diff {fd}",
                g[i]
            );
        }
    }

    #[test]
    fn snapshot_forward_matches_candle_forward() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let m = Mlp::new("q", 24, 32, 5, &mut rng).unwrap();
        let mut x = vec![0.0f32; 3 * 24];
        normal_fill(&mut rng, &mut x);
        let t = Tensor::from_vec(x.clone(), (3, 24), &Device::Cpu).unwrap();
        let want = m
            .forward(&t)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let w = m.snapshot().unwrap();
        let mut got = vec![0.0f32; 15];
        w.forward(&x, 3, &mut Scratch::default(), &mut got);
        for (a, b) in got.iter().zip(&want) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }
}
