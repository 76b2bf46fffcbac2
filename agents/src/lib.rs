//! GAINS and the baselines on candle (issue 3).
