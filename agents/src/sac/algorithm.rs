//! [`Algorithm`]: what a method may change in the shared SAC/TQC update, each with the
//! default the shared update uses. A method implements only what makes it different (see
//! `methods/`); the learner, the split update, [`crate::Agent::grad_norms`], checkpoints and
//! the weights blob all go through it, so no method is dispatched anywhere else.

use candle_core::Tensor;

use super::{Agent, BatchTensors, UpdateStats};
use crate::Error;
use crate::buffer::flags;
use crate::config::AgentConfig;
use crate::policy::Selection;

/// A parameter group of the learner: what one loss trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    /// The continuous critics (their targets follow by Polyak).
    Critics,
    /// The discrete (gripper) critic.
    Grip,
    /// The actor pi.
    Actor,
    /// IBRL's behaviour-cloned policy.
    Bc,
}

/// What one update does with each loss: [`crate::Agent::update`] steps the parameters,
/// [`crate::Agent::grad_norms`] records each parameter's gradient norm instead. A method's
/// [`Algorithm::train`] is written once against it.
pub trait Steps {
    /// Trains `group` on `loss` (or records its gradients).
    fn step(&mut self, agent: &mut Agent, group: Group, loss: &Tensor) -> Result<(), Error>;
    /// SAC's temperature step on the batch's `log pi` (or records its gradient).
    fn temperature(&mut self, agent: &mut Agent, log_pi: &[f32]);
    /// Polyak update of the target networks (nothing when recording).
    fn polyak(&mut self, agent: &Agent) -> Result<(), Error>;
    /// Whether every loss is wanted even where this update would skip it (`actor_every`).
    fn every_loss(&self) -> bool;
}

/// One method: the paper's GAINS or one of its baselines. Every hook has the default of the
/// shared update (SAC with scalar twin critics and clipped double-Q targets, the paper's
/// reward, a Double-DQN gripper critic, one sample of pi while exploring).
pub trait Algorithm: Sync + std::fmt::Debug {
    /// The continuous critics' reward from the task reward `r` and the transition's
    /// [`flags`]. Default: the paper's (Problem Formulation): -1 on a safety violation and
    /// -1 on the transition before an intervention.
    fn reward(&self, _cfg: &AgentConfig, r: f32, f: u32) -> f32 {
        paper_reward(r, f)
    }

    /// Quantile critics (K atoms, truncated targets Eq. tqc_Q, quantile Huber loss Eq.
    /// critic_loss) instead of scalar ones.
    fn distributional(&self, _cfg: &AgentConfig) -> bool {
        false
    }

    /// Whether the method trains critics at all (Sirius: none).
    fn has_critics(&self) -> bool {
        true
    }

    /// Whether it has a behaviour-cloned policy beside the actor (IBRL).
    fn has_bc(&self) -> bool {
        false
    }

    /// Behaviour-cloning steps on intervention data before RL starts (IBRL).
    fn pretrain_steps(&self, _cfg: &AgentConfig) -> u64 {
        0
    }

    /// How an exploring policy picks its action.
    fn selection(&self, _cfg: &AgentConfig) -> Selection {
        Selection::Single
    }

    /// The next action of the Bellman target and its `log pi`: `a' ~ pi(.|s')`.
    fn target_action(&self, agent: &mut Agent, s2: &Tensor) -> Result<(Tensor, Tensor), Error> {
        agent.sample_actions(s2)
    }

    /// Whether the Bellman target carries SAC's entropy term `-alpha log pi(a'|s')`.
    fn entropy_in_target(&self) -> bool {
        true
    }

    /// The actor loss and the batch's detached `log pi`: SAC's (Eq. actor loss).
    fn actor_loss(
        &self,
        agent: &mut Agent,
        bt: &BatchTensors,
    ) -> Result<(Tensor, Vec<f32>), Error> {
        agent.sac_actor_loss(bt)
    }

    /// Whether the temperature alpha is learned (SAC's automatic entropy tuning).
    fn learns_temperature(&self) -> bool {
        true
    }

    /// The loss of the pre-training / behaviour-cloning step ([`Algorithm::has_bc`]).
    fn bc_loss(&self, _agent: &Agent, _bt: &BatchTensors) -> Result<Tensor, Error> {
        Err(Error::Config("method has no BC policy".into()))
    }

    /// One update's losses in order, each handed to `steps`. Default: the shared update
    /// (critics, discrete critic, actor, temperature, Polyak).
    fn train(
        &self,
        agent: &mut Agent,
        bt: &BatchTensors,
        steps: &mut dyn Steps,
    ) -> Result<UpdateStats, Error> {
        agent.sac_train(bt, steps)
    }

    /// Whether the two-thread update ([`crate::Agent::update`] at 2+ threads) may run this
    /// method: it computes the default target action, actor loss and [`Algorithm::train`]
    /// itself, so a method overriding any of them must return `false`.
    fn splits(&self) -> bool {
        true
    }
}

/// The paper's reward (Problem Formulation): the task reward, -1 on a safety violation, -1
/// on the transition before an intervention.
pub fn paper_reward(r: f32, f: u32) -> f32 {
    let mut r = r;
    if f & flags::SAFETY_VIOLATION != 0 {
        r -= 1.0;
    }
    if f & flags::PRE_INTERVENTION != 0 {
        r -= 1.0;
    }
    r
}
