//! GAINS and the baselines on candle (issue 3).

pub mod ops;
pub mod simd;
