//! Observation normalisation fitted to the warm-up observations: `(obs - mean) * scale`
//! with `scale = 1 / max(std, OBS_STD_FLOOR)` per component (see `AgentConfig::obs_shift`).
//! Raw HIL-RM observations mix centimetres and radians; unnormalised, GAINS barely learns.

/// Smallest standard deviation the observation normalisation divides by (5 cm, 0.05 rad):
/// a component that barely moved during warm-up (a resting cube's height) must not blow up
/// once it does move.
pub const OBS_STD_FLOOR: f64 = 0.05;

/// Per-component mean and `1 / max(std, OBS_STD_FLOOR)` of the observations seen.
#[derive(Default)]
pub struct ObsStats {
    n: u64,
    sum: Vec<f64>,
    sq: Vec<f64>,
}

impl ObsStats {
    pub fn count(&self) -> u64 {
        self.n
    }

    pub fn add(&mut self, obs: &[f32]) {
        if self.sum.is_empty() {
            self.sum = vec![0.0; obs.len()];
            self.sq = vec![0.0; obs.len()];
        }
        self.n += 1;
        for ((s, q), &x) in self.sum.iter_mut().zip(&mut self.sq).zip(obs) {
            *s += f64::from(x);
            *q += f64::from(x) * f64::from(x);
        }
    }

    pub fn shift_scale(&self) -> (Vec<f32>, Vec<f32>) {
        let n = self.n.max(1) as f64;
        self.sum
            .iter()
            .zip(&self.sq)
            .map(|(&s, &q)| {
                let m = s / n;
                let sd = (q / n - m * m).max(0.0).sqrt().max(OBS_STD_FLOOR);
                (m as f32, (1.0 / sd) as f32)
            })
            .unzip()
    }
}
