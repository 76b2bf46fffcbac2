//! The weights blob: what the learner publishes to the actor over the weights channel, one
//! f32 slice in shared memory. Part of what the actor links (with `policy.rs`), not the
//! learner's update.

use crate::Error;
use crate::config::AgentConfig;
use crate::nn::MlpWeights;

/// Weights a learner publishes to actors (policy, critics for pessimistic exploration, the
/// discrete critic, IBRL's BC policy), versioned by the learner's update count.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyWeights {
    pub version: u64,
    pub actor: MlpWeights,
    pub critics: Vec<MlpWeights>,
    pub grip: Option<MlpWeights>,
    pub bc: Option<MlpWeights>,
}

/// The five header words of a [`PolicyWeights::to_flat`] blob.
pub(crate) struct FlatHeader {
    pub(crate) version: u64,
    pub(crate) critics: usize,
    pub(crate) has_grip: bool,
    pub(crate) has_bc: bool,
}

impl FlatHeader {
    /// Words before the first network's parameters.
    pub(crate) const LEN: usize = 5;

    /// `[version_lo, version_hi, n_critics, has_grip, has_bc]` as f32 bit patterns.
    pub(crate) fn words(&self) -> [f32; Self::LEN] {
        [
            f32::from_bits(self.version as u32),
            f32::from_bits((self.version >> 32) as u32),
            f32::from_bits(self.critics as u32),
            f32::from_bits(self.has_grip as u32),
            f32::from_bits(self.has_bc as u32),
        ]
    }

    pub(crate) fn parse(v: &[f32]) -> Result<Self, Error> {
        if v.len() < Self::LEN {
            return Err(Error::Input("policy weights: too short".into()));
        }
        Ok(Self {
            version: v[0].to_bits() as u64 | ((v[1].to_bits() as u64) << 32),
            critics: v[2].to_bits() as usize,
            has_grip: v[3].to_bits() == 1,
            has_bc: v[4].to_bits() == 1,
        })
    }
}

impl PolicyWeights {
    /// Flattens into one f32 slice for a shared-memory weights channel:
    /// `[version_lo, version_hi, n_critics, has_grip, has_bc]` (as f32 bit patterns) then each
    /// network's `theta` in the order actor, critics, grip, bc. Dimensions are not stored:
    /// both sides build them from the same config.
    pub fn to_flat(&self) -> Vec<f32> {
        let mut v = FlatHeader {
            version: self.version,
            critics: self.critics.len(),
            has_grip: self.grip.is_some(),
            has_bc: self.bc.is_some(),
        }
        .words()
        .to_vec();
        v.extend_from_slice(&self.actor.theta);
        for c in &self.critics {
            v.extend_from_slice(&c.theta);
        }
        for n in self.grip.iter().chain(self.bc.iter()) {
            v.extend_from_slice(&n.theta);
        }
        v
    }

    /// Inverse of [`PolicyWeights::to_flat`] for an agent built from `cfg`.
    pub fn from_flat(cfg: &AgentConfig, v: &[f32]) -> Result<Self, Error> {
        let bad = |m: &str| Error::Input(format!("policy weights: {m}"));
        let hdr = FlatHeader::parse(v)?;
        let (o, a, h) = (cfg.obs_dim, cfg.act_dim, cfg.hidden);
        let dims = |inp, out| crate::nn::MlpDims {
            inp,
            hidden: h,
            out,
        };
        let mut at = FlatHeader::LEN;
        let mut next = |d: crate::nn::MlpDims| -> Result<MlpWeights, Error> {
            let end = at + d.len();
            let s = v
                .get(at..end)
                .ok_or_else(|| bad("too short for the config's shapes"))?;
            at = end;
            MlpWeights::from_theta(d, s.to_vec())
        };
        let actor = next(dims(o, 2 * a))?;
        let critics = (0..hdr.critics)
            .map(|_| next(dims(o + a, cfg.atoms())))
            .collect::<Result<Vec<_>, _>>()?;
        let grip = if hdr.has_grip {
            Some(next(dims(o, cfg.gripper_actions))?)
        } else {
            None
        };
        let bc = if hdr.has_bc {
            Some(next(dims(o, a))?)
        } else {
            None
        };
        if at != v.len() {
            return Err(bad("longer than the config's shapes"));
        }
        Ok(Self {
            version: hdr.version,
            actor,
            critics,
            grip,
            bc,
        })
    }
}
