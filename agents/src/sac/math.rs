//! The update's pure arithmetic: critic atoms, Q_min, log-densities and the three Bellman
//! targets (Eq. tqc_Q, clipped double Q, Eq. ddqn_q_loss's Double DQN).

use candle_core::{Device, Tensor};

use crate::Error;
use crate::nn::Mlp;
use crate::ops;
use crate::policy::argmax;

pub(crate) fn critic_atoms(critics: &[Mlp], s: &Tensor, a: &Tensor) -> Result<Tensor, Error> {
    let x = Tensor::cat(&[s, a], 1)?;
    let outs = critics
        .iter()
        .map(|c| c.forward(&x))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Tensor::cat(&outs, 1)?)
}

/// `min_m mean_k z_k^m(s, a)` over the given critics: `[B]`. The critics are frozen (no
/// parameter gradient; the actor loss only needs dQ/da).
pub(crate) fn q_min_of(critics: &[Mlp], s: &Tensor, a: &Tensor) -> Result<Tensor, Error> {
    let mut q: Option<Tensor> = None;
    for qm in critic_means_frozen(critics, s, a)? {
        q = Some(match q {
            None => qm,
            Some(p) => p.minimum(&qm)?,
        });
    }
    q.ok_or_else(|| Error::Config("method has no critics".into()))
}

/// `mean_k z_k^m(s, a)` of each critic, frozen (gradients flow only into `a`): M x `[B]`.
pub(crate) fn critic_means_frozen(
    critics: &[Mlp],
    s: &Tensor,
    a: &Tensor,
) -> Result<Vec<Tensor>, Error> {
    let x = Tensor::cat(&[s, a], 1)?;
    critics
        .iter()
        .map(|c| Ok(c.forward_frozen(&x)?.mean(1)?))
        .collect()
}

/// `log pi(a|s)` of given actions under the tanh-Gaussian head `out: [B, 2A]`: `[B]`
/// (Gaussian density of `atanh(a)` with the tanh change of variables).
pub(crate) fn log_prob_of(out: &Tensor, a: &Tensor, act_dim: usize) -> Result<Tensor, Error> {
    let av = a.flatten_all()?.to_vec1::<f32>()?;
    let (u, jac): (Vec<f32>, Vec<f32>) = av
        .iter()
        .map(|&x| {
            let x = x.clamp(-1.0 + 1e-6, 1.0 - 1e-6);
            (x.atanh(), -(1.0 - x * x + 1e-6).ln() - 0.918_938_5)
        })
        .unzip();
    let shape = a.shape();
    let u = Tensor::from_vec(u, shape, &Device::Cpu)?;
    let jac = Tensor::from_vec(jac, shape, &Device::Cpu)?;
    let mu = out.narrow(1, 0, act_dim)?;
    let ls = out
        .narrow(1, act_dim, act_dim)?
        .clamp(ops::LOG_STD_MIN, ops::LOG_STD_MAX)?;
    let zs = ((u - mu)? * ls.neg()?.exp()?)?;
    let lp = (((zs.sqr()? * -0.5)? - ls)? + jac)?;
    Ok(lp.sum(1)?)
}

pub(crate) fn one_hot(idx: &[u32], n: usize) -> Result<Tensor, Error> {
    let mut v = vec![0.0f32; idx.len() * n];
    for (r, &i) in idx.iter().enumerate() {
        v[r * n + i as usize] = 1.0;
    }
    Ok(Tensor::from_vec(v, (idx.len(), n), &Device::Cpu)?)
}

/// Eq. tqc_Q: per row, sort the M*K target atoms ascending, keep the lowest `keep` = M*K - d,
/// and form `y_j = r + gamma (1 - done) (z_j - alpha log pi(a'|s'))`.
#[allow(clippy::too_many_arguments)]
pub fn truncated_targets(
    z: &[f32],
    mk: usize,
    keep: usize,
    r: &[f32],
    done: &[f32],
    log_pi: &[f32],
    alpha: f32,
    gamma: f32,
) -> Vec<f32> {
    let mut y = Vec::with_capacity(r.len() * keep);
    let mut row = vec![0.0f32; mk];
    for b in 0..r.len() {
        row.copy_from_slice(&z[b * mk..(b + 1) * mk]);
        row.sort_unstable_by(f32::total_cmp);
        let g = gamma * (1.0 - done[b]);
        y.extend(
            row[..keep]
                .iter()
                .map(|&zj| r[b] + g * (zj - alpha * log_pi[b])),
        );
    }
    y
}

/// Scalar critics: `y = r + gamma (1 - done) (min_m Q_target^m - alpha log pi)`.
pub fn clipped_double_q_targets(
    q: &[f32],
    m: usize,
    r: &[f32],
    done: &[f32],
    log_pi: &[f32],
    alpha: f32,
    gamma: f32,
) -> Vec<f32> {
    (0..r.len())
        .map(|b| {
            let qmin = q[b * m..(b + 1) * m]
                .iter()
                .copied()
                .fold(f32::INFINITY, f32::min);
            r[b] + gamma * (1.0 - done[b]) * (qmin - alpha * log_pi[b])
        })
        .collect()
}

/// Double DQN target: the online network picks `argmax_a Q(s', a)`, the target network
/// values it.
pub fn double_dqn_targets(
    q_online: &[f32],
    q_target: &[f32],
    n: usize,
    r: &[f32],
    done: &[f32],
    gamma: f32,
) -> Vec<f32> {
    (0..r.len())
        .map(|b| {
            let row = &q_online[b * n..(b + 1) * n];
            let best = argmax(row);
            r[b] + gamma * (1.0 - done[b]) * q_target[b * n + best]
        })
        .collect()
}
