//! Adam on the networks' parameters (one `torch.optim.Adam` of the PyTorch peer per group)
//! and on the temperature's logarithm.

use candle_core::{Tensor, Var, backprop::GradStore};

use crate::Error;
use crate::nn::Mlp;
use crate::ops::{self, AdamCoeffs, Moments};

pub(crate) const ADAM_BETA1: f32 = 0.9;
pub(crate) const ADAM_BETA2: f32 = 0.999;
pub(crate) const ADAM_EPS: f32 = 1e-8;

/// Trainable parameters with their Adam state (one `torch.optim.Adam` of the peer).
#[derive(Debug)]
pub(crate) struct ParamGroup {
    pub(crate) names: Vec<String>,
    /// Named blocks of each tensor (`theta` holds a whole MLP), for per-parameter reports.
    pub(crate) segments: Vec<Vec<(String, std::ops::Range<usize>)>>,
    pub(crate) vars: Vec<Var>,
    pub(crate) moments: Vec<Moments>,
    /// Adam step count t.
    pub(crate) t: u64,
}

impl ParamGroup {
    pub(crate) fn new(nets: &[&Mlp]) -> Self {
        let (mut names, mut vars, mut moments, mut segments) = (vec![], vec![], vec![], vec![]);
        for net in nets {
            for (n, v) in net.vars() {
                moments.push(Moments::zeros(v.elem_count()));
                names.push(n);
                vars.push(v.clone());
                let segs = net.dims().segments();
                segments.push(
                    segs.into_iter()
                        .map(|(s, r, _)| (format!("{}.{s}", net.name()), r))
                        .collect(),
                );
            }
        }
        Self {
            names,
            segments,
            vars,
            moments,
            t: 0,
        }
    }

    /// Advances the step count and returns the coefficients of that step.
    pub(crate) fn next_coeffs(&mut self, lr: f32) -> AdamCoeffs {
        self.t += 1;
        let t = self.t as i32;
        AdamCoeffs {
            lr,
            beta1: ADAM_BETA1,
            beta2: ADAM_BETA2,
            eps: ADAM_EPS,
            bc1: 1.0 - ADAM_BETA1.powi(t),
            bc2: 1.0 - ADAM_BETA2.powi(t),
        }
    }

    /// One Adam step on every parameter; a parameter the loss did not reach is an error.
    pub(crate) fn step(&mut self, grads: &GradStore, lr: f32) -> Result<(), Error> {
        let c = self.next_coeffs(lr);
        for ((v, m), n) in self.vars.iter().zip(&mut self.moments).zip(&self.names) {
            adam_var(v, m, n, &[grads], c)?;
        }
        Ok(())
    }

    /// L2 norm of the gradient of each parameter block (every weight matrix, bias, gamma
    /// and beta separately); 0 when the loss did not reach it.
    pub(crate) fn grad_norms(&self, grads: &GradStore) -> Result<Vec<(String, f32)>, Error> {
        let mut out = vec![];
        for (v, segs) in self.vars.iter().zip(&self.segments) {
            let g = match grads.get(v.as_tensor()) {
                Some(g) => g.flatten_all()?.to_vec1::<f32>()?,
                None => vec![0.0; v.elem_count()],
            };
            for (name, r) in segs {
                let h = r.len() / 3;
                // LayerNorm blocks hold three parameters: report each.
                if name.ends_with(".ln") {
                    for (i, part) in ["bias", "gamma", "beta"].iter().enumerate() {
                        let s = &g[r.start + i * h..r.start + (i + 1) * h];
                        out.push((
                            format!("{name}.{part}"),
                            s.iter().map(|x| x * x).sum::<f32>().sqrt(),
                        ));
                    }
                } else {
                    out.push((
                        name.clone(),
                        g[r.clone()].iter().map(|x| x * x).sum::<f32>().sqrt(),
                    ));
                }
            }
        }
        Ok(out)
    }
}

/// Adam on one parameter with the sum of its gradients in `grads` (the batch halves of a
/// split update); a parameter the loss did not reach is an error.
pub(crate) fn adam_var(
    v: &Var,
    m: &mut Moments,
    name: &str,
    grads: &[&GradStore],
    c: AdamCoeffs,
) -> Result<(), Error> {
    fn get<'g>(g: &'g GradStore, v: &Var, name: &str) -> Result<&'g Tensor, Error> {
        g.get(v.as_tensor())
            .ok_or_else(|| Error::MissingGradient(name.to_string()))
    }
    let get = |g| get(g, v, name);
    match grads {
        [g] => ops::adam_step(v.as_tensor(), get(g)?, m, c)?,
        [g0, g1] => ops::adam_step_sum(v.as_tensor(), get(g0)?, get(g1)?, m, c)?,
        _ => return Err(Error::Config("adam: one or two gradient stores".into())),
    }
    Ok(())
}
