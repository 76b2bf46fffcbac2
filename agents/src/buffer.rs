//! Replay buffers: the online buffer (every transition) and the intervention buffer (human or
//! expert transitions and demonstrations), each a memory-mapped ring file in the run directory,
//! and batches drawn from both (HIL-SERL's 50/50 by default).
//!
//! The files hold a [`Header`] then `capacity` fixed-size records of 32-bit words:
//! `[reward, done, gripper, flags, obs.., action.., next_obs..]`. A record is written before
//! the header's count moves past it, and the pages live in the kernel's page cache, so a
//! learner process that crashes loses no stored transition; a restarted one maps the files
//! back with [`ReplayBuffers::open`].

use std::fs::OpenOptions;
use std::path::{Path, PathBuf};

use bytemuck::{Pod, Zeroable};
use memmap2::MmapMut;
use rand::Rng;

use crate::Error;
use crate::config::AgentConfig;

/// Bits of a transition's `flags`.
pub mod flags {
    /// The action came from the human/expert (I_t = 1).
    pub const INTERVENTION: u32 = 1;
    /// The transition immediately before an intervention (the paper's -1 penalty).
    pub const PRE_INTERVENTION: u32 = 2;
    /// The episode ended on a safety violation (the paper's -1 penalty).
    pub const SAFETY_VIOLATION: u32 = 4;
    pub const SUCCESS: u32 = 8;
    /// The discrete gripper state changed on this step (-0.05 for the discrete critic).
    pub const GRIPPER_CHANGED: u32 = 16;
    /// An offline demonstration (goes to the intervention buffer, Sirius label "demo").
    pub const DEMO: u32 = 32;
    /// Set by the buffer on the steps before an intervention starts (Sirius's
    /// "pre-intervention" label); the window length is `sirius.pre_intervention_steps`.
    pub const PRE_INTERVENTION_WINDOW: u32 = 64;
}

/// One transition as the actor builds it. `reward` is the task reward only (success reward,
/// time penalty or dense reward); the -1 penalties are carried by `flags` so each method can
/// compose its own reward (RLIF and HIL-SERL differ there).
#[derive(Debug, Clone, Copy)]
pub struct Transition<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub gripper: u32,
    pub reward: f32,
    pub done: bool,
    pub next_obs: &'a [f32],
    pub flags: u32,
}

const MAGIC: [u8; 8] = *b"GAINSRB1";
const HEAD_WORDS: usize = 4;

#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct Header {
    magic: [u8; 8],
    obs_dim: u32,
    act_dim: u32,
    capacity: u64,
    /// Total records ever pushed; the ring holds the last `min(pushed, capacity)`.
    pushed: u64,
    _reserved: [u64; 4],
}

const HEADER_BYTES: usize = std::mem::size_of::<Header>();

/// One memory-mapped ring of transitions.
#[derive(Debug)]
pub struct MmapRing {
    path: PathBuf,
    map: MmapMut,
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    words: usize,
}

impl MmapRing {
    fn words(obs_dim: usize, act_dim: usize) -> usize {
        HEAD_WORDS + 2 * obs_dim + act_dim
    }

    /// Opens `path`, creating it when missing. An existing file must have been made with the
    /// same dimensions and capacity.
    pub fn open(
        path: &Path,
        obs_dim: usize,
        act_dim: usize,
        capacity: usize,
    ) -> Result<Self, Error> {
        let words = Self::words(obs_dim, act_dim);
        let bytes = HEADER_BYTES + capacity * words * 4;
        let io = |e: std::io::Error| Error::Io {
            path: path.to_path_buf(),
            source: e,
        };
        let fresh = !path.exists();
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let bad = |msg: String| Error::Buffer {
            path: path.to_path_buf(),
            msg,
        };
        let fresh = fresh || len == 0;
        if fresh {
            file.set_len(bytes as u64).map_err(io)?;
        } else if len < HEADER_BYTES as u64 {
            return Err(bad(format!("file is {len} bytes, shorter than its header")));
        }
        // SAFETY: the file is ours (run directory) and stays open and sized for the map's life;
        // no other process truncates it.
        let mut map = unsafe { MmapMut::map_mut(&file) }.map_err(io)?;
        let h: &mut Header = bytemuck::from_bytes_mut(&mut map[..HEADER_BYTES]);
        if fresh {
            *h = Header {
                magic: MAGIC,
                obs_dim: obs_dim as u32,
                act_dim: act_dim as u32,
                capacity: capacity as u64,
                pushed: 0,
                _reserved: [0; 4],
            };
        } else if h.magic != MAGIC {
            return Err(bad("not a GAINS replay buffer (bad magic)".into()));
        } else if (h.obs_dim as usize, h.act_dim as usize, h.capacity as usize)
            != (obs_dim, act_dim, capacity)
        {
            return Err(bad(format!(
                "made for obs {} act {} capacity {}, config wants obs {obs_dim} act {act_dim} capacity {capacity}",
                h.obs_dim, h.act_dim, h.capacity
            )));
        } else if len != bytes as u64 {
            return Err(bad(format!(
                "file is {len} bytes, expected {bytes} (truncated?)"
            )));
        }
        Ok(Self {
            path: path.to_path_buf(),
            map,
            obs_dim,
            act_dim,
            capacity,
            words,
        })
    }

    fn header(&self) -> &Header {
        bytemuck::from_bytes(&self.map[..HEADER_BYTES])
    }

    pub fn pushed(&self) -> u64 {
        self.header().pushed
    }

    /// Forgets the records pushed after the first `pushed` (a resumed in-process run going
    /// back to its checkpoint). Refused when later pushes overwrote records of that state.
    pub fn rewind(&mut self, pushed: u64) -> Result<(), Error> {
        let now = self.pushed();
        if pushed > now || now > pushed.max(self.capacity as u64) {
            return Err(Error::Buffer {
                path: self.path.clone(),
                msg: format!(
                    "cannot go back from {now} records to {pushed}: the ring of {} has \
                     overwritten records of that state",
                    self.capacity
                ),
            });
        }
        let h: &mut Header = bytemuck::from_bytes_mut(&mut self.map[..HEADER_BYTES]);
        h.pushed = pushed;
        Ok(())
    }

    pub fn len(&self) -> usize {
        (self.pushed() as usize).min(self.capacity)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn body(&self) -> &[u32] {
        bytemuck::cast_slice(&self.map[HEADER_BYTES..])
    }

    fn body_mut(&mut self) -> &mut [u32] {
        bytemuck::cast_slice_mut(&mut self.map[HEADER_BYTES..])
    }

    /// The record in ring slot `slot`.
    fn record(&self, slot: usize) -> &[u32] {
        &self.body()[slot * self.words..(slot + 1) * self.words]
    }

    pub fn push(&mut self, t: &Transition) -> Result<(), Error> {
        let (o, a) = (self.obs_dim, self.act_dim);
        if t.obs.len() != o || t.next_obs.len() != o || t.action.len() != a {
            return Err(Error::Input(format!(
                "transition has obs {} next_obs {} action {}, buffer wants obs {o} action {a}",
                t.obs.len(),
                t.next_obs.len(),
                t.action.len()
            )));
        }
        let slot = (self.pushed() % self.capacity as u64) as usize;
        let w = self.words;
        let r = &mut self.body_mut()[slot * w..(slot + 1) * w];
        r[0] = t.reward.to_bits();
        r[1] = (t.done as u32 as f32).to_bits();
        r[2] = t.gripper;
        r[3] = t.flags;
        let f: &mut [f32] = bytemuck::cast_slice_mut(&mut r[HEAD_WORDS..]);
        f[..o].copy_from_slice(t.obs);
        f[o..o + a].copy_from_slice(t.action);
        f[o + a..].copy_from_slice(t.next_obs);
        let h: &mut Header = bytemuck::from_bytes_mut(&mut self.map[..HEADER_BYTES]);
        h.pushed += 1;
        Ok(())
    }

    /// ORs `bits` into the flags of the record pushed `back` pushes ago (0 = newest), if
    /// it is still in the ring.
    fn or_flags_back(&mut self, back: usize, bits: u32) -> Option<u32> {
        let n = self.pushed() as usize;
        if back >= self.len() {
            return None;
        }
        let slot = (n - 1 - back) % self.capacity;
        let w = self.words;
        let f = &mut self.body_mut()[slot * w + 3];
        let old = *f;
        *f |= bits;
        Some(old)
    }

    fn flags_back(&self, back: usize) -> Option<(u32, bool)> {
        if back >= self.len() {
            return None;
        }
        let slot = (self.pushed() as usize - 1 - back) % self.capacity;
        let r = self.record(slot);
        Some((r[3], f32::from_bits(r[1]) != 0.0))
    }

    /// Appends the record in ring position `i` (0 = oldest kept) to `batch`.
    pub fn copy_into(&self, i: usize, batch: &mut Batch) {
        let start = (self.pushed() as usize).saturating_sub(self.capacity);
        let slot = (start + i) % self.capacity;
        let r = self.record(slot);
        let (o, a) = (self.obs_dim, self.act_dim);
        let f: &[f32] = bytemuck::cast_slice(&r[HEAD_WORDS..]);
        batch.reward.push(f32::from_bits(r[0]));
        batch.done.push(f32::from_bits(r[1]));
        batch.gripper.push(r[2]);
        batch.flags.push(r[3]);
        batch.obs.extend_from_slice(&f[..o]);
        batch.act.extend_from_slice(&f[o..o + a]);
        batch.next_obs.extend_from_slice(&f[o + a..]);
    }

    /// Asynchronous write-back to the file (for a machine crash, not needed for a process one).
    pub fn flush_async(&self) -> Result<(), Error> {
        self.map.flush_async().map_err(|e| Error::Io {
            path: self.path.clone(),
            source: e,
        })
    }
}

/// Every record of a ring file written by [`MmapRing`], oldest first, read without mapping
/// or changing it (demonstrations: `gains demos`). The header must name `obs_dim` and
/// `act_dim`, and the file must be whole.
pub fn read_ring(path: &Path, obs_dim: usize, act_dim: usize) -> Result<Batch, Error> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let bad = |msg: String| Error::Buffer {
        path: path.to_path_buf(),
        msg,
    };
    if bytes.len() < HEADER_BYTES {
        return Err(bad(format!(
            "file is {} bytes, shorter than its header",
            bytes.len()
        )));
    }
    let h: Header = bytemuck::pod_read_unaligned(&bytes[..HEADER_BYTES]);
    if h.magic != MAGIC {
        return Err(bad("not a GAINS replay buffer (bad magic)".into()));
    }
    if (h.obs_dim as usize, h.act_dim as usize) != (obs_dim, act_dim) {
        return Err(bad(format!(
            "made for obs {} act {}, expected obs {obs_dim} act {act_dim}",
            h.obs_dim, h.act_dim
        )));
    }
    let words = MmapRing::words(obs_dim, act_dim);
    let capacity = h.capacity as usize;
    let want = HEADER_BYTES + capacity * words * 4;
    if bytes.len() != want {
        return Err(bad(format!(
            "file is {} bytes, expected {want} (truncated?)",
            bytes.len()
        )));
    }
    let n = (h.pushed as usize).min(capacity);
    let start = (h.pushed as usize).saturating_sub(capacity);
    let body: Vec<u32> = bytes[HEADER_BYTES..]
        .chunks_exact(4)
        .map(|c| u32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let mut batch = Batch::default();
    for i in 0..n {
        let slot = (start + i) % capacity;
        let r = &body[slot * words..(slot + 1) * words];
        let f: Vec<f32> = r[HEAD_WORDS..].iter().map(|&w| f32::from_bits(w)).collect();
        batch.push(&Transition {
            obs: &f[..obs_dim],
            action: &f[obs_dim..obs_dim + act_dim],
            gripper: r[2],
            reward: f32::from_bits(r[0]),
            done: f32::from_bits(r[1]) != 0.0,
            next_obs: &f[obs_dim + act_dim..],
            flags: r[3],
        });
    }
    Ok(batch)
}

/// A training batch in row-major `Vec`s, reused between updates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    pub obs: Vec<f32>,
    pub act: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub reward: Vec<f32>,
    pub done: Vec<f32>,
    pub gripper: Vec<u32>,
    pub flags: Vec<u32>,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    pub fn clear(&mut self) {
        self.obs.clear();
        self.act.clear();
        self.next_obs.clear();
        self.reward.clear();
        self.done.clear();
        self.gripper.clear();
        self.flags.clear();
    }

    /// Row `i` as a transition.
    pub fn row(&self, i: usize) -> Transition<'_> {
        let n = self.len();
        let (o, a) = (self.obs.len() / n.max(1), self.act.len() / n.max(1));
        Transition {
            obs: &self.obs[i * o..(i + 1) * o],
            action: &self.act[i * a..(i + 1) * a],
            gripper: self.gripper[i],
            reward: self.reward[i],
            done: self.done[i] != 0.0,
            next_obs: &self.next_obs[i * o..(i + 1) * o],
            flags: self.flags[i],
        }
    }

    pub fn push(&mut self, t: &Transition) {
        self.obs.extend_from_slice(t.obs);
        self.act.extend_from_slice(t.action);
        self.next_obs.extend_from_slice(t.next_obs);
        self.reward.push(t.reward);
        self.done.push(t.done as u32 as f32);
        self.gripper.push(t.gripper);
        self.flags.push(t.flags);
    }
}

/// The online and intervention buffers of one run.
#[derive(Debug)]
pub struct ReplayBuffers {
    pub online: MmapRing,
    pub intervention: MmapRing,
    fraction: f32,
    pre_window: usize,
}

impl ReplayBuffers {
    /// Maps (or creates) `dir/online.buf` and `dir/intervention.buf`.
    pub fn open(dir: &Path, cfg: &AgentConfig) -> Result<Self, Error> {
        std::fs::create_dir_all(dir).map_err(|e| Error::Io {
            path: dir.to_path_buf(),
            source: e,
        })?;
        let (o, a) = (cfg.obs_dim, cfg.act_dim);
        Ok(Self {
            online: MmapRing::open(&dir.join("online.buf"), o, a, cfg.online_capacity)?,
            intervention: MmapRing::open(
                &dir.join("intervention.buf"),
                o,
                a,
                cfg.intervention_capacity,
            )?,
            fraction: cfg.intervention_fraction,
            pre_window: cfg.sirius.pre_intervention_steps,
        })
    }

    /// Both rings back to `(online, intervention)` records ([`MmapRing::rewind`]).
    pub fn rewind(&mut self, (online, intervention): (u64, u64)) -> Result<(), Error> {
        self.online.rewind(online)?;
        self.intervention.rewind(intervention)
    }

    /// Records ever pushed into each ring, `(online, intervention)`.
    pub fn pushed(&self) -> (u64, u64) {
        (self.online.pushed(), self.intervention.pushed())
    }

    /// Stores `t` in the online buffer, and also in the intervention buffer when it is an
    /// intervention or demonstration. The first step of an intervention segment labels the
    /// steps before it (same episode) with `PRE_INTERVENTION_WINDOW`.
    pub fn push(&mut self, t: &Transition) -> Result<(), Error> {
        if t.flags & flags::INTERVENTION != 0 {
            let starts_segment = match self.online.flags_back(0) {
                Some((f, done)) => f & flags::INTERVENTION == 0 && !done,
                None => false,
            };
            if starts_segment {
                for back in 0..self.pre_window {
                    match self.online.flags_back(back) {
                        // A `done` record ends the previous episode: stop there.
                        Some((f, done)) if f & flags::INTERVENTION == 0 && !done => {
                            self.online
                                .or_flags_back(back, flags::PRE_INTERVENTION_WINDOW);
                        }
                        _ => break,
                    }
                }
            }
        }
        self.online.push(t)?;
        if t.flags & (flags::INTERVENTION | flags::DEMO) != 0 {
            self.intervention.push(t)?;
        }
        Ok(())
    }

    /// Fills `batch` with `size` transitions from the intervention buffer alone (IBRL's BC
    /// pre-training on demonstrations).
    pub fn sample_intervention(
        &self,
        rng: &mut impl Rng,
        size: usize,
        batch: &mut Batch,
    ) -> Result<(), Error> {
        if self.intervention.is_empty() {
            return Err(Error::Input(
                "cannot sample from an empty intervention buffer".into(),
            ));
        }
        batch.clear();
        for _ in 0..size {
            let i = rng.random_range(0..self.intervention.len());
            self.intervention.copy_into(i, batch);
        }
        Ok(())
    }

    /// Fills `batch` with `size` transitions: `fraction` of them from the intervention buffer
    /// (all from online while it is empty), the rest from the online buffer, uniformly.
    pub fn sample(&self, rng: &mut impl Rng, size: usize, batch: &mut Batch) -> Result<(), Error> {
        if self.online.is_empty() && self.intervention.is_empty() {
            return Err(Error::Input("cannot sample from empty buffers".into()));
        }
        batch.clear();
        let from_int = if self.intervention.is_empty() {
            0
        } else if self.online.is_empty() {
            size
        } else {
            ((size as f32) * self.fraction).round() as usize
        };
        for _ in 0..from_int {
            let i = rng.random_range(0..self.intervention.len());
            self.intervention.copy_into(i, batch);
        }
        for _ in from_int..size {
            let i = rng.random_range(0..self.online.len());
            self.online.copy_into(i, batch);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn cfg(cap: usize) -> AgentConfig {
        AgentConfig {
            obs_dim: 3,
            act_dim: 2,
            online_capacity: cap,
            intervention_capacity: cap,
            ..Default::default()
        }
    }

    fn tr(obs: &[f32; 3], flags: u32, done: bool) -> Transition<'_> {
        Transition {
            obs,
            action: &[0.5, -0.5],
            gripper: 1,
            reward: obs[0],
            done,
            next_obs: obs,
            flags,
        }
    }

    #[test]
    fn restart_maps_stored_transitions_back_and_ring_wraps() {
        let dir = tempfile::tempdir().unwrap();
        {
            let mut b = ReplayBuffers::open(dir.path(), &cfg(4)).unwrap();
            for i in 0..6 {
                b.push(&tr(
                    &[i as f32, 0.0, 0.0],
                    if i == 5 { flags::INTERVENTION } else { 0 },
                    false,
                ))
                .unwrap();
            }
        } // dropped without any explicit save, as a crashed learner
        let b = ReplayBuffers::open(dir.path(), &cfg(4)).unwrap();
        assert_eq!(
            (b.online.pushed(), b.online.len(), b.intervention.len()),
            (6, 4, 1)
        );
        let mut batch = Batch::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        b.sample(&mut rng, 200, &mut batch).unwrap();
        // Half from the intervention buffer (reward 5), the rest from the last 4 online.
        assert!(batch.reward.iter().filter(|&&r| r == 5.0).count() >= 100);
        assert!(batch.reward.iter().all(|&r| (2.0..=5.0).contains(&r)));
        assert_eq!(batch.act.len(), 400);
        assert_eq!(batch.gripper[0], 1);
        // A mismatched config is refused, not silently reinterpreted.
        let err = ReplayBuffers::open(dir.path(), &cfg(8)).unwrap_err();
        assert!(err.to_string().contains("capacity"), "{err}");
    }

    #[test]
    fn intervention_start_labels_the_preceding_window_within_the_episode() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = cfg(64);
        c.sirius.pre_intervention_steps = 3;
        let mut b = ReplayBuffers::open(dir.path(), &c).unwrap();
        let z = [0.0f32; 3];
        b.push(&tr(&z, 0, true)).unwrap(); // previous episode's last step
        for _ in 0..5 {
            b.push(&tr(&z, 0, false)).unwrap();
        }
        b.push(&tr(&z, flags::INTERVENTION, false)).unwrap();
        b.push(&tr(&z, flags::INTERVENTION, false)).unwrap();
        let marked: Vec<bool> = (0..8)
            .map(|back| b.online.flags_back(back).unwrap().0 & flags::PRE_INTERVENTION_WINDOW != 0)
            .collect();
        assert_eq!(
            marked,
            [false, false, true, true, true, false, false, false]
        );
    }

    #[test]
    fn wrong_sized_transition_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let mut b = ReplayBuffers::open(dir.path(), &cfg(4)).unwrap();
        let t = Transition {
            obs: &[0.0; 2],
            ..tr(&[0.0; 3], 0, false)
        };
        assert!(b.push(&t).is_err());
        assert_eq!(b.online.len(), 0);
    }
}
