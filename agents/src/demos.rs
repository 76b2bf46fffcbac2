//! Demonstrations on disk (`gains demos`, `gains train --demos`): a folder holding
//! `demos.buf`, the transitions as one replay ring file in the intervention buffer's format
//! ([`crate::buffer`]), and `demos.toml`, what they were made for (task, layout, reward,
//! dimensions) with a checksum of `demos.buf`, so a run of another task or a damaged file is
//! refused before anything starts.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::Error;
use crate::buffer::{Batch, MmapRing, read_ring};

pub const META: &str = "demos.toml";
pub const RECORDS: &str = "demos.buf";
pub const FORMAT: &str = "gains-demos-1";

/// `demos.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoMeta {
    pub format: String,
    pub task: String,
    /// The reset layout (`standard` | `wide`): it decides how many action components the
    /// agent drives.
    pub spread: String,
    /// The reward the transitions store (`sparse` | `sparse-time-penalty` | `dense`).
    pub reward: String,
    pub obs_dim: usize,
    /// The agent's continuous action components (the stored actions').
    pub act_dim: usize,
    pub seed: u64,
    /// Expert episodes run, and those kept (the successful ones).
    pub episodes: u32,
    pub kept_episodes: u32,
    pub transitions: u64,
    /// The expert's success over `episodes`.
    pub expert_success_rate: f64,
    /// FNV-1a 64 of `demos.buf`, hex.
    pub checksum: String,
}

/// What a run needs its demonstrations to match.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoTarget<'a> {
    pub task: &'a str,
    pub spread: &'a str,
    pub reward: &'a str,
    pub obs_dim: usize,
    pub act_dim: usize,
}

impl DemoMeta {
    /// Every way the demonstrations differ from what `want` needs (empty: they fit).
    pub fn mismatches(&self, want: &DemoTarget) -> Vec<String> {
        let mut d = Vec::new();
        let mut cmp = |k: &str, have: String, need: String| {
            if have != need {
                d.push(format!("{k} {have} (the run: {need})"));
            }
        };
        cmp("task", self.task.clone(), want.task.into());
        cmp("spread", self.spread.clone(), want.spread.into());
        cmp("reward", self.reward.clone(), want.reward.into());
        cmp(
            "obs_dim",
            self.obs_dim.to_string(),
            want.obs_dim.to_string(),
        );
        cmp(
            "act_dim",
            self.act_dim.to_string(),
            want.act_dim.to_string(),
        );
        d
    }
}

/// Demonstrations read back and checked.
#[derive(Clone, Debug)]
pub struct Demos {
    pub dir: PathBuf,
    pub meta: DemoMeta,
    pub records: Batch,
}

fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

/// Writes `records` and `meta` (its `transitions` and `checksum` filled in here) into `dir`,
/// which must exist and hold neither file. `demos.toml` is written last, so a folder
/// without it was interrupted.
pub fn write(dir: &Path, mut meta: DemoMeta, records: &Batch) -> Result<DemoMeta, Error> {
    let (buf, toml_path) = (dir.join(RECORDS), dir.join(META));
    for p in [&buf, &toml_path] {
        if p.exists() {
            return Err(Error::Input(format!("{} exists already", p.display())));
        }
    }
    if records.is_empty() {
        return Err(Error::Input("no demonstration transitions to write".into()));
    }
    {
        let mut ring = MmapRing::open(&buf, meta.obs_dim, meta.act_dim, records.len())?;
        for i in 0..records.len() {
            ring.push(&records.row(i))?;
        }
    }
    let bytes = std::fs::read(&buf).map_err(io(&buf))?;
    meta.format = FORMAT.into();
    meta.transitions = records.len() as u64;
    meta.checksum = format!("{:016x}", fnv1a64(&bytes));
    let text = toml::to_string(&meta).map_err(|e| Error::Config(e.to_string()))?;
    let tmp = dir.join(format!("{META}.tmp"));
    std::fs::write(&tmp, text).map_err(io(&tmp))?;
    std::fs::rename(&tmp, &toml_path).map_err(io(&toml_path))?;
    Ok(meta)
}

/// Reads `dir`'s demonstrations: the metadata, then the records, checked against the
/// checksum, the recorded count and dimensions.
pub fn load(dir: &Path) -> Result<Demos, Error> {
    let toml_path = dir.join(META);
    let bad = |p: &Path, msg: String| Error::Buffer {
        path: p.to_path_buf(),
        msg,
    };
    if !toml_path.exists() {
        return Err(bad(
            &toml_path,
            format!(
                "missing: {} holds no demonstrations (made by `gains demos`; an interrupted \
                 one writes no {META})",
                dir.display()
            ),
        ));
    }
    let text = std::fs::read_to_string(&toml_path).map_err(io(&toml_path))?;
    let meta: DemoMeta =
        toml::from_str(&text).map_err(|e| bad(&toml_path, format!("damaged: {e}")))?;
    if meta.format != FORMAT {
        return Err(bad(
            &toml_path,
            format!("of format {:?}, this gains reads {FORMAT:?}", meta.format),
        ));
    }
    let buf = dir.join(RECORDS);
    let bytes = std::fs::read(&buf).map_err(io(&buf))?;
    let sum = format!("{:016x}", fnv1a64(&bytes));
    if sum != meta.checksum {
        return Err(bad(
            &buf,
            format!(
                "damaged: checksum {sum}, {META} records {} (changed after `gains demos` wrote it)",
                meta.checksum
            ),
        ));
    }
    let records = read_ring(&buf, meta.obs_dim, meta.act_dim)?;
    if records.len() as u64 != meta.transitions {
        return Err(bad(
            &buf,
            format!(
                "holds {} transitions, {META} records {}",
                records.len(),
                meta.transitions
            ),
        ));
    }
    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
    let all = [
        &records.obs,
        &records.act,
        &records.next_obs,
        &records.reward,
    ];
    if !all.iter().all(|v| finite(v)) {
        return Err(bad(&buf, "holds values that are not finite".into()));
    }
    Ok(Demos {
        dir: dir.to_path_buf(),
        meta,
        records,
    })
}

/// [`load`], then refused unless the demonstrations fit `want`.
pub fn load_for(dir: &Path, want: &DemoTarget) -> Result<Demos, Error> {
    let d = load(dir)?;
    let diff = d.meta.mismatches(want);
    if !diff.is_empty() {
        return Err(Error::Input(format!(
            "the demonstrations in {} were made for another run: {}",
            dir.display(),
            diff.join("; ")
        )));
    }
    Ok(d)
}

/// The observation normalisation fitted to the demonstrations' observations (what a run
/// with demonstrations uses instead of its warm-up's, so the BC policy pre-trained on them
/// sees the inputs it will act on).
pub fn obs_normalisation(records: &Batch) -> (Vec<f32>, Vec<f32>) {
    let mut s = crate::obsnorm::ObsStats::default();
    let n = records.len();
    let o = records.obs.len() / n.max(1);
    for i in 0..n {
        s.add(&records.obs[i * o..(i + 1) * o]);
    }
    s.shift_scale()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::buffer::{Transition, flags};

    fn meta() -> DemoMeta {
        DemoMeta {
            format: String::new(),
            task: "pick-cube".into(),
            spread: "standard".into(),
            reward: "sparse".into(),
            obs_dim: 3,
            act_dim: 2,
            seed: 7,
            episodes: 2,
            kept_episodes: 2,
            transitions: 0,
            expert_success_rate: 1.0,
            checksum: String::new(),
        }
    }

    fn records(n: usize) -> Batch {
        let mut b = Batch::default();
        for i in 0..n {
            let o = [i as f32, 1.0, -2.0];
            b.push(&Transition {
                obs: &o,
                action: &[0.5, -0.25],
                gripper: (i % 2) as u32,
                reward: if i + 1 == n { 10.0 } else { 0.0 },
                done: i + 1 == n,
                next_obs: &[i as f32 + 1.0, 1.0, -2.0],
                flags: flags::DEMO | flags::INTERVENTION,
            });
        }
        b
    }

    fn target() -> DemoTarget<'static> {
        DemoTarget {
            task: "pick-cube",
            spread: "standard",
            reward: "sparse",
            obs_dim: 3,
            act_dim: 2,
        }
    }

    #[test]
    fn written_demonstrations_read_back_whole() {
        let dir = tempfile::tempdir().unwrap();
        let r = records(5);
        let m = write(dir.path(), meta(), &r).unwrap();
        assert_eq!(m.transitions, 5);
        let d = load_for(dir.path(), &target()).unwrap();
        assert_eq!(d.records, r);
        assert_eq!(d.meta, m);
        assert!(
            d.records
                .flags
                .iter()
                .all(|&f| f & flags::DEMO != 0 && f & flags::INTERVENTION != 0)
        );
        // Never over an earlier set.
        assert!(write(dir.path(), meta(), &r).is_err());
    }

    #[test]
    fn another_task_or_layout_or_a_damaged_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), meta(), &records(4)).unwrap();
        let err = load_for(
            dir.path(),
            &DemoTarget {
                task: "open-cabinet",
                act_dim: 6,
                ..target()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("task pick-cube (the run: open-cabinet)") && err.contains("act_dim"),
            "{err}"
        );
        // One flipped bit in a record.
        let buf = dir.path().join(RECORDS);
        let mut bytes = std::fs::read(&buf).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 1;
        std::fs::write(&buf, &bytes).unwrap();
        let err = load(dir.path()).unwrap_err().to_string();
        assert!(err.contains("damaged"), "{err}");
        // A folder without demonstrations.
        let empty = tempfile::tempdir().unwrap();
        let err = load(empty.path()).unwrap_err().to_string();
        assert!(err.contains("holds no demonstrations"), "{err}");
    }
}
