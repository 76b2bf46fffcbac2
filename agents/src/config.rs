//! Agent configuration. Every number of the paper's hyper-parameter table ("Key
//! Hyperparameters of GAINS") is a default here; the TOML form is the `[agent]` table of a
//! run's `config.toml`.

use serde::{Deserialize, Serialize};

use crate::Error;
pub use crate::nn::Precision;

/// Pessimistic exploration's score of a candidate ([`AgentConfig::explore_score`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ExploreScore {
    /// `min_m mean(sort(z^m)[..lower])`.
    #[default]
    PerCritic,
    /// `mean(sort(z^1 ++ ... ++ z^M)[..lower_pooled])`.
    Pooled,
}

pub use crate::methods::Method;

/// GAINS ablations of the paper's "Ablation Studies" (all `true` = full GAINS).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ablation {
    /// `false`: execute a single sample of pi instead of the best of N candidates.
    pub pessimistic_exploration: bool,
    /// `false`: scalar critics (one output each, clipped double-Q target, squared loss).
    pub distributional: bool,
    /// `false`: Huber threshold kappa = 1 instead of kappa = R (the success reward).
    pub reward_scaled_huber: bool,
    /// `false`: no -1 on the transition before an intervention (the intervention signal
    /// unused, as HIL-SERL). Not one of the paper's ablations: a diagnostic of how much a
    /// late operator's signal costs.
    pub intervention_penalty: bool,
    /// `false`: the SAC actor maximises the mean over the critics of their atom means (TQC's
    /// actor) instead of the minimum. Not one of the paper's ablations: a diagnostic of how
    /// much the actor's extra pessimism on top of the truncated targets costs.
    pub actor_min: bool,
}

impl Default for Ablation {
    fn default() -> Self {
        Self {
            pessimistic_exploration: true,
            distributional: true,
            reward_scaled_huber: true,
            intervention_penalty: true,
            actor_min: true,
        }
    }
}

/// RLIF reward variants (appendix "Baselines Implementation").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RlifVariant {
    /// As published: the only reward is -1 on the transition before an intervention.
    Original,
    /// The paper's fair variant: also keeps the success reward and the safety penalty.
    #[default]
    Fair,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RlifConfig {
    pub variant: RlifVariant,
}

impl Default for RlifConfig {
    fn default() -> Self {
        Self {
            variant: RlifVariant::Fair,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AwacConfig {
    /// Temperature beta of the advantage weight exp(A / beta).
    pub beta: f32,
    /// Upper clip of exp(A / beta), as in common AWAC implementations.
    pub max_weight: f32,
}

impl Default for AwacConfig {
    fn default() -> Self {
        Self {
            beta: 1.0,
            max_weight: 100.0,
        }
    }
}

/// Sirius sample weights per label (Liu et al., RSS 2023, "intervention-based reweighting").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SiriusConfig {
    pub weight_demo: f32,
    pub weight_rollout: f32,
    pub weight_intervention: f32,
    pub weight_pre_intervention: f32,
    /// Steps before an intervention labelled "pre-intervention".
    pub pre_intervention_steps: usize,
}

impl Default for SiriusConfig {
    fn default() -> Self {
        Self {
            weight_demo: 1.0,
            weight_rollout: 1.0,
            weight_intervention: 2.0,
            weight_pre_intervention: 0.0,
            pre_intervention_steps: 15,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IbrlConfig {
    /// Gradient steps of behaviour cloning on the intervention buffer before RL starts.
    pub bc_pretrain_steps: usize,
}

impl Default for IbrlConfig {
    fn default() -> Self {
        Self {
            bc_pretrain_steps: 2000,
        }
    }
}

/// Everything the learner and the actor's policy need. Dimensions default to Pick-Cube in
/// state mode (observation 18, end-effector action 6, binary gripper).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AgentConfig {
    pub method: Method,
    pub seed: u64,
    pub obs_dim: usize,
    /// Continuous action dimensions (end-effector pose increment).
    pub act_dim: usize,
    /// Discrete actions of the Double-DQN critic (gripper, or the rope's vertical z);
    /// 0 disables it.
    pub gripper_actions: usize,
    pub hidden: usize,
    pub batch_size: usize,
    /// Critic number M.
    pub critics: usize,
    /// Quantile bins K.
    pub quantiles: usize,
    /// Truncated Q drop dim: atoms dropped per critic (d = this * M in the paper's notation).
    pub drop_per_critic: usize,
    /// Success reward R; the Huber threshold kappa equals it unless ablated.
    pub success_reward: f32,
    /// Pessimistic exploration threshold tau_th (0.5 Pick-Cube / Straighten-Rope,
    /// 0.7 Arrange-Boxes / Open-Cabinet).
    pub tau_th: f32,
    /// Candidate actions N sampled for pessimistic exploration.
    pub candidates: usize,
    /// How pessimistic exploration scores a candidate: `per-critic` (default) sorts each
    /// critic's K atoms, averages those with tau <= tau_th and takes the minimum over the
    /// critics; `pooled` sorts the M*K atoms together and averages those with tau <= tau_th
    /// (the literal sum over j in {1..M} of Eq. pessimistic exploration).
    pub explore_score: ExploreScore,
    /// `false` (default): GAINS samples pi until its critics' first update (weights version
    /// 0), since untrained critics have no lower tail to be pessimistic about. `true`: the
    /// best of N from the first decision, as the benchmarks need to time the real decision
    /// while their learner never updates. Not in the paper.
    pub pessimistic_untrained: bool,
    /// The actor and the temperature step on every `actor_every`-th update; the updates
    /// between train the critics alone (HIL-SERL's critic-to-actor ratio, `cta_ratio`). 1 =
    /// every update trains all. Not in the paper's table.
    pub actor_every: u32,
    /// Arithmetic of the networks' 256 x 256 layers in exploration decisions: `int8`
    /// (default; AVX-512 VNNI, per-column weight and per-row activation scales, bf16 where
    /// the CPU lacks VNNI), `bf16` (AVX-512 BF16, f32 accumulation), `f32`. The learner and
    /// the deterministic policy (evaluation) always run f32.
    pub explore_precision: Precision,
    /// Configs written before `explore_precision`: true = bf16, false = f32 (wins when set).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bf16_explore: Option<bool>,
    pub learning_rate: f32,
    /// Discount factor gamma.
    pub gamma: f32,
    /// Polyak rate of the target networks.
    pub polyak_tau: f32,
    /// Rate of the averaged policy that evaluation acts with (the deterministic policy of
    /// `gains eval`, the training's curve and final evaluation): after every actor step the
    /// average moves towards the actor (and, every update, the gripper critic's average
    /// towards it) by `max(policy_average, 1 / n)` at the n-th step, i.e. a plain mean for
    /// the first `1 / policy_average` steps, then an exponential one. Exploration and the
    /// targets use the latest weights, so training is unchanged. 0 = evaluate the latest
    /// weights. Weight averaging as in Nikishin et al. 2018 ("Improving stability in deep
    /// reinforcement learning with weight averaging"); not in the paper.
    pub policy_average: f32,
    pub init_temperature: f32,
    /// Target entropy; `None` = -act_dim / 2 (as the PyTorch peer).
    pub target_entropy: Option<f32>,
    /// Penalty on the discrete critic's reward when the gripper state changes.
    pub gripper_change_penalty: f32,
    /// `true`: the transition before an intervention ends the agent's episode in every
    /// Bellman target (no bootstrap past the takeover), so what the operator achieves after
    /// taking over is not part of the value of the action that summoned them. `false`
    /// (default, the paper's Eq. tqc_Q, which masks only terminal states): the operator's
    /// help is bootstrapped into it. Not in the paper.
    pub intervention_ends_episode: bool,
    /// Weight of Q-filtered behaviour cloning in the SAC actor's loss (0, the default: none,
    /// as in the paper): pi's action is pulled toward the operator's on intervention and
    /// demonstration rows where the critics rate the operator's action higher.
    pub q_filter_bc: f32,
    /// Exploration of the discrete action: with this probability a uniformly random one
    /// instead of the Double-DQN argmax, which alone never tries an action it rates lower
    /// (HIL-SERL leans on interventions for that). Not in the paper's table.
    pub gripper_epsilon: f32,
    /// Steps a random discrete action, once drawn, is kept (1 = plain epsilon-greedy). A
    /// gripper opened or closed for one 0.1 s step barely moves, so a single random step
    /// may never show the critic what a grasp is worth (the gripper takes ~3 steps to close).
    /// Not in the paper's table. Default 1: holding 5 steps was not better on Pick-Cube.
    pub gripper_explore_hold: u32,
    /// Decisions keep the previous discrete action unless another one's Q is higher by this
    /// much: hysteresis against a gripper that chatters where the critic's two values are
    /// close (HIL-SERL's gripper critic has a "stay" action for the same reason). 0 = plain
    /// argmax. Not in the paper's table.
    pub gripper_margin: f32,
    /// Observation normalisation `(obs - obs_shift) * obs_scale`, applied by the learner and
    /// the policy alike; empty = raw observations. The in-process trainer fits it to the
    /// warm-up transitions. Not in the paper.
    pub obs_shift: Vec<f32>,
    pub obs_scale: Vec<f32>,
    pub online_capacity: usize,
    pub intervention_capacity: usize,
    /// Fraction of each batch drawn from the intervention buffer (HIL-SERL's 50/50).
    pub intervention_fraction: f32,
    pub ablation: Ablation,
    pub rlif: RlifConfig,
    pub awac: AwacConfig,
    pub sirius: SiriusConfig,
    pub ibrl: IbrlConfig,
}

impl Default for AgentConfig {
    fn default() -> Self {
        Self {
            method: Method::Gains,
            seed: 0,
            obs_dim: 18,
            act_dim: 6,
            gripper_actions: 2,
            hidden: 256,
            batch_size: 256,
            critics: 2,
            quantiles: 25,
            drop_per_critic: 2,
            success_reward: 10.0,
            tau_th: 0.5,
            candidates: 16,
            explore_score: ExploreScore::PerCritic,
            pessimistic_untrained: false,
            actor_every: 1,
            explore_precision: Precision::Int8,
            bf16_explore: None,
            learning_rate: 3e-4,
            gamma: 0.97,
            polyak_tau: 0.005,
            policy_average: 0.0,
            init_temperature: 1.0,
            target_entropy: None,
            gripper_change_penalty: 0.05,
            intervention_ends_episode: false,
            q_filter_bc: 0.0,
            gripper_epsilon: 0.1,
            gripper_explore_hold: 1,
            gripper_margin: 0.0,
            obs_shift: Vec::new(),
            obs_scale: Vec::new(),
            online_capacity: 1_000_000,
            intervention_capacity: 1_000_000,
            intervention_fraction: 0.5,
            ablation: Ablation::default(),
            rlif: RlifConfig::default(),
            awac: AwacConfig::default(),
            sirius: SiriusConfig::default(),
            ibrl: IbrlConfig::default(),
        }
    }
}

impl AgentConfig {
    pub fn from_toml_str(s: &str) -> Result<Self, Error> {
        let cfg: Self = toml::from_str(s).map_err(|e| Error::Config(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// This config with the keys of a partial TOML document replaced (tables merge key by
    /// key), e.g. `batch_size = 128` or `[ablation]\npessimistic_exploration = false`.
    pub fn with_overrides(&self, toml_src: &str) -> Result<Self, Error> {
        fn merge(base: &mut toml::Table, over: toml::Table) {
            for (k, v) in over {
                match (base.get_mut(&k), v) {
                    (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
                    (_, v) => {
                        base.insert(k, v);
                    }
                }
            }
        }
        let err = |e: &dyn std::fmt::Display| Error::Config(e.to_string());
        let mut base: toml::Table = toml::from_str(&self.to_toml_string()?).map_err(|e| err(&e))?;
        let over: toml::Table = toml::from_str(toml_src).map_err(|e| err(&e))?;
        merge(&mut base, over);
        Self::from_toml_str(&toml::to_string(&base).map_err(|e| err(&e))?)
    }

    pub fn to_toml_string(&self) -> Result<String, Error> {
        toml::to_string(self).map_err(|e| Error::Config(e.to_string()))
    }

    /// The exploration decisions' [`Precision`] (the legacy `bf16_explore` first).
    pub fn explore_precision(&self) -> Precision {
        match self.bf16_explore {
            Some(true) => Precision::Bf16,
            Some(false) => Precision::F32,
            None => self.explore_precision,
        }
    }

    /// Atoms per critic actually used: K, or 1 for scalar critics.
    pub fn atoms(&self) -> usize {
        if self.distributional() {
            self.quantiles
        } else {
            1
        }
    }

    /// Whether the critics are quantile critics ([`crate::Algorithm::distributional`]: GAINS
    /// unless ablated; baselines are scalar).
    pub fn distributional(&self) -> bool {
        self.method.algorithm().distributional(self)
    }

    /// Huber threshold kappa (= R, or 1 under the "kappa = 1" ablation).
    pub fn kappa(&self) -> f32 {
        if self.ablation.reward_scaled_huber {
            self.success_reward
        } else {
            1.0
        }
    }

    /// Target atoms kept after truncation: M*K - d.
    pub fn kept_atoms(&self) -> usize {
        self.critics * self.atoms() - self.drop_per_critic * self.critics
    }

    /// Writes the normalised observation rows of `obs` into `out` (a copy when there is no
    /// normalisation).
    pub fn normalize_obs(&self, obs: &[f32], out: &mut Vec<f32>) {
        out.clear();
        out.extend_from_slice(obs);
        if self.obs_scale.is_empty() {
            return;
        }
        for row in out.chunks_exact_mut(self.obs_dim) {
            for ((x, m), s) in row.iter_mut().zip(&self.obs_shift).zip(&self.obs_scale) {
                *x = (*x - m) * s;
            }
        }
    }

    pub fn target_entropy(&self) -> f32 {
        self.target_entropy.unwrap_or(-(self.act_dim as f32) / 2.0)
    }

    pub fn validate(&self) -> Result<(), Error> {
        let bad = |m: &str| Err(Error::Config(m.to_string()));
        if self.obs_dim == 0 || self.act_dim == 0 || self.hidden == 0 || self.batch_size == 0 {
            return bad("obs_dim, act_dim, hidden and batch_size must be positive");
        }
        if self.actor_every == 0 {
            return bad("actor_every must be at least 1 (1 = the actor trains on every update)");
        }
        if self.critics == 0 || self.quantiles == 0 || self.candidates == 0 {
            return bad("critics, quantiles and candidates must be positive");
        }
        if self.distributional() && self.drop_per_critic >= self.quantiles {
            return bad("drop_per_critic must be below quantiles");
        }
        if [
            self.tau_th,
            self.intervention_fraction,
            self.gripper_epsilon,
            self.polyak_tau,
            self.policy_average,
        ]
        .iter()
        .any(|v| !(0.0..=1.0).contains(v))
        {
            return bad(
                "tau_th, intervention_fraction, gripper_epsilon, polyak_tau and policy_average must lie in [0, 1]",
            );
        }
        if self.obs_shift.len() != self.obs_scale.len()
            || !(self.obs_shift.is_empty() || self.obs_shift.len() == self.obs_dim)
            || self
                .obs_shift
                .iter()
                .chain(&self.obs_scale)
                .any(|v| !v.is_finite())
        {
            return bad("obs_shift and obs_scale must both be empty or obs_dim finite values");
        }
        if !(self.q_filter_bc.is_finite() && self.q_filter_bc >= 0.0) {
            return bad("q_filter_bc must be a finite weight >= 0");
        }
        if self.gripper_explore_hold == 0 {
            return bad("gripper_explore_hold must be at least 1");
        }
        if !(self.gripper_margin.is_finite() && self.gripper_margin >= 0.0) {
            return bad("gripper_margin must be finite and >= 0");
        }
        if self.gripper_actions == 1 {
            return bad("gripper_actions must be 0 (none) or at least 2");
        }
        if self.online_capacity == 0 || self.intervention_capacity == 0 {
            return bad("buffer capacities must be positive");
        }
        Ok(())
    }

    /// Number of atoms with tau_j <= tau_th, tau_j = (j - 0.5) / K (at least one).
    pub fn lower_tail_atoms(&self) -> usize {
        lower_count(self.atoms(), self.tau_th)
    }

    /// Atoms with tau <= tau_th among the M*K pooled ones (`ExploreScore::Pooled`).
    pub fn pooled_lower_tail_atoms(&self) -> usize {
        lower_count(self.critics * self.atoms(), self.tau_th)
    }
}

/// Atoms of `k` (taus `(j + 0.5) / k`) with tau <= tau_th; at least one.
fn lower_count(k: usize, tau_th: f32) -> usize {
    let n = (0..k)
        .filter(|&j| (j as f32 + 0.5) / k as f32 <= tau_th + 1e-6)
        .count();
    n.max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_paper_table() {
        let c = AgentConfig::default();
        assert_eq!((c.drop_per_critic, c.critics, c.quantiles), (2, 2, 25));
        assert_eq!(
            (c.kappa(), c.tau_th, c.learning_rate, c.gamma),
            (10.0, 0.5, 3e-4, 0.97)
        );
        assert_eq!(c.kept_atoms(), 46);
        // tau_j = (j - 0.5)/25 <= 0.5 for j = 1..13 (tau_13 = 0.5 exactly, as in the peer).
        assert_eq!(c.lower_tail_atoms(), 13);
    }

    #[test]
    fn toml_round_trip_and_partial_files() {
        let c = AgentConfig::default();
        let s = c.to_toml_string().unwrap();
        assert_eq!(AgentConfig::from_toml_str(&s).unwrap(), c);
        let p = AgentConfig::from_toml_str(
            "method = \"rlif\"\ntau_th = 0.7\n[ablation]\nreward_scaled_huber = false\n[rlif]\nvariant = \"original\"\n",
        )
        .unwrap();
        assert_eq!(p.method, Method::Rlif);
        assert_eq!(p.rlif.variant, RlifVariant::Original);
        assert_eq!(p.kappa(), 1.0);
        assert_eq!(p.tau_th, 0.7);
        assert!(!p.distributional(), "baselines use scalar critics");
        assert!(AgentConfig::from_toml_str("quantiles = 0").is_err());
        assert!(AgentConfig::from_toml_str("no_such_key = 1").is_err());
        let o = c
            .with_overrides("batch_size = 64\n[ablation]\ndistributional = false\n")
            .unwrap();
        assert_eq!((o.batch_size, o.ablation.distributional), (64, false));
        assert!(
            o.ablation.pessimistic_exploration,
            "other table keys are kept"
        );
        assert!(c.with_overrides("no_such_key = 1").is_err());
    }
}
