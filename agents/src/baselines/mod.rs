//! The baselines of the paper's "Baselines Implementation" appendix. All share GAINS's
//! encoders (MLPs), buffers (50/50 online/intervention), Double-DQN gripper critic and runtime,
//! as the paper states; each file holds only what makes its method different.

pub mod awac;
pub mod hil_serl;
pub mod ibrl;
pub mod rlif;
pub mod sirius;
