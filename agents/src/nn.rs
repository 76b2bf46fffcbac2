//! The paper's two-layer MLP (256 units, LayerNorm, SiLU), as trainable candle `Var`s
//! ([`Mlp`]) and as a plain-slice inference copy for the actor's decisions ([`MlpWeights`]).
//!
//! Layout: `x -> [Linear -> LayerNorm -> SiLU] x 2 -> Linear`, the same as the PyTorch peer's
//! `mlp()`. Linear weights are stored `[in, out]` (so `x @ w` needs no transpose) and each
//! hidden layer's linear bias sits with the LayerNorm parameters in one `[3, H]` tensor
//! `(bias, gamma, beta)`, the operand of the fused [`ops::ln_silu`].

use candle_core::{DType, Device, Tensor, Var};
use rand::Rng;

use crate::{Error, ops};

/// One MLP of trainable parameters.
#[derive(Debug)]
pub struct Mlp {
    name: String,
    dims: (usize, usize, usize),
    w0: Var,
    ln0: Var,
    w1: Var,
    ln1: Var,
    w2: Var,
    b2: Var,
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
        let dev = Device::Cpu;
        let lin =
            |rng: &mut dyn rand::RngCore, i: usize, o: usize| -> Result<(Var, Vec<f32>), Error> {
                let bound = 1.0 / (i as f32).sqrt();
                let w = (0..i * o)
                    .map(|_| rng.random_range(-bound..bound))
                    .collect::<Vec<_>>();
                let b = (0..o)
                    .map(|_| rng.random_range(-bound..bound))
                    .collect::<Vec<_>>();
                Ok((Var::from_vec(w, (i, o), &dev)?, b))
            };
        let ln = |b: Vec<f32>| -> Result<Var, Error> {
            let h = b.len();
            let mut p = b;
            p.extend(std::iter::repeat_n(1.0f32, h));
            p.extend(std::iter::repeat_n(0.0f32, h));
            Ok(Var::from_vec(p, (3, h), &dev)?)
        };
        let (w0, b0) = lin(rng, inp, hidden)?;
        let (w1, b1) = lin(rng, hidden, hidden)?;
        let (w2, b2) = lin(rng, hidden, out)?;
        Ok(Self {
            name: name.to_string(),
            dims: (inp, hidden, out),
            w0,
            ln0: ln(b0)?,
            w1,
            ln1: ln(b1)?,
            w2,
            b2: Var::from_vec(b2, out, &dev)?,
        })
    }

    pub fn dims(&self) -> (usize, usize, usize) {
        self.dims
    }

    /// `x: [B, in] -> [B, out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, Error> {
        let h = ops::ln_silu(&x.matmul(self.w0.as_tensor())?, self.ln0.as_tensor())?;
        let h = ops::ln_silu(&h.matmul(self.w1.as_tensor())?, self.ln1.as_tensor())?;
        Ok(h.matmul(self.w2.as_tensor())?
            .broadcast_add(self.b2.as_tensor())?)
    }

    /// Parameters with their checkpoint names, in a fixed order.
    pub fn vars(&self) -> Vec<(String, &Var)> {
        let n = &self.name;
        vec![
            (format!("{n}.l0.w"), &self.w0),
            (format!("{n}.l0.ln"), &self.ln0),
            (format!("{n}.l1.w"), &self.w1),
            (format!("{n}.l1.ln"), &self.ln1),
            (format!("{n}.out.w"), &self.w2),
            (format!("{n}.out.b"), &self.b2),
        ]
    }

    /// Copies every parameter of `other` (same shapes) into `self`.
    pub fn copy_from(&self, other: &Mlp) -> Result<(), Error> {
        for ((_, d), (_, s)) in self.vars().into_iter().zip(other.vars()) {
            d.set(&s.as_tensor().copy()?)?;
        }
        Ok(())
    }

    /// A plain-slice copy for inference.
    pub fn snapshot(&self) -> Result<MlpWeights, Error> {
        let v = |t: &Var| -> Result<Vec<f32>, Error> {
            Ok(t.as_tensor()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?)
        };
        let (inp, hidden, out) = self.dims;
        Ok(MlpWeights {
            inp,
            hidden,
            out,
            w0: v(&self.w0)?,
            ln0: v(&self.ln0)?,
            w1: v(&self.w1)?,
            ln1: v(&self.ln1)?,
            w2: v(&self.w2)?,
            b2: v(&self.b2)?,
        })
    }
}

/// Inference-only copy of an [`Mlp`]: what the learner publishes and the actor runs.
#[derive(Debug, Clone, PartialEq)]
pub struct MlpWeights {
    pub inp: usize,
    pub hidden: usize,
    pub out: usize,
    pub w0: Vec<f32>,
    pub ln0: Vec<f32>,
    pub w1: Vec<f32>,
    pub ln1: Vec<f32>,
    pub w2: Vec<f32>,
    pub b2: Vec<f32>,
}

/// `dst[m, n] = a[m, k] @ b[k, n]`, all row-major, single-threaded (decisions are small).
fn matmul(dst: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize) {
    assert!(dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n);
    // SAFETY: the slices cover the row-major m x k, k x n and m x n extents asserted above.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            1,
            n as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// Reused activations of [`MlpWeights::forward`]; grows on demand, never shrinks.
#[derive(Debug, Default)]
pub struct Scratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

impl MlpWeights {
    /// `x: [rows, inp]` -> `out: [rows, out]`, no allocation once `scratch` has grown.
    pub fn forward(&self, x: &[f32], rows: usize, scratch: &mut Scratch, out: &mut [f32]) {
        let h = self.hidden;
        scratch.a.resize(rows * h, 0.0);
        scratch.b.resize(rows * h, 0.0);
        matmul(&mut scratch.a, x, &self.w0, rows, self.inp, h);
        ops::ln_silu_slices(&scratch.a, &self.ln0, h, &mut scratch.b);
        matmul(&mut scratch.a, &scratch.b, &self.w1, rows, h, h);
        ops::ln_silu_slices(&scratch.a, &self.ln1, h, &mut scratch.b);
        matmul(out, &scratch.b, &self.w2, rows, h, self.out);
        for r in out[..rows * self.out].chunks_exact_mut(self.out) {
            r.iter_mut().zip(&self.b2).for_each(|(o, b)| *o += b);
        }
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
