//! Checkpoints: one safetensors file with every network's weights, every Adam moment, the
//! temperature and its Adam state, and (in the metadata) the step counters, the Adam step
//! counts, the RNG position, the method and shapes, and a checksum of all tensor bytes.
//! A resumed agent continues exactly where it stopped. A file that is truncated, altered, or
//! made for another method/shape is refused with an [`Error::Checkpoint`] saying why.
//!
//! A checkpoint without the averaged policy's networks (`policy_average`: written before
//! they existed, or with the average off) loads with the average set to the latest weights.
//!
//! The replay buffers are not copied: they already live, memory-mapped, in the run directory.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, TensorView};

use crate::Error;
use crate::nn::Mlp;
use crate::sac::{Agent, ParamGroup};

const FORMAT: &str = "gains-checkpoint-1";

/// The file name of a run's snapshot of the whole agent at `env_steps`
/// (`checkpoints/step_<N>.safetensors`: the learning curve, the value distribution).
pub fn snapshot_file(env_steps: u64) -> String {
    format!("step_{env_steps:08}.safetensors")
}

/// The env steps of a [`snapshot_file`] name; `None` for any other file.
pub fn snapshot_step(file_name: &str) -> Option<u64> {
    file_name
        .strip_prefix("step_")?
        .strip_suffix(".safetensors")?
        .parse()
        .ok()
}

fn err(path: &Path, msg: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

/// FNV-1a over names and bytes, in name order.
fn checksum(tensors: &BTreeMap<String, (Vec<usize>, Vec<u8>)>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |b: &[u8]| {
        for &x in b {
            h ^= x as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    for (n, (shape, bytes)) in tensors {
        eat(n.as_bytes());
        for d in shape {
            eat(&(*d as u64).to_le_bytes());
        }
        eat(bytes);
    }
    h
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    bytemuck::cast_slice(v).to_vec()
}

fn all_mlps(a: &Agent) -> Vec<&Mlp> {
    let n = &a.nets;
    let mut v: Vec<&Mlp> = vec![&n.actor];
    v.extend(n.critics.iter());
    v.extend(n.critics_t.iter());
    v.extend(n.grip.iter());
    v.extend(n.grip_t.iter());
    v.extend(n.bc.iter());
    v.extend(n.actor_avg.iter());
    v.extend(n.grip_avg.iter());
    v
}

/// The network an averaged one starts from when a checkpoint has no average (written before
/// `policy_average` existed, or with it at 0): `actor_avg.theta` -> `actor.theta`.
fn average_source(name: &str) -> Option<String> {
    let (net, rest) = name.split_once('.')?;
    Some(format!("{}.{rest}", net.strip_suffix("_avg")?))
}

fn groups(a: &Agent) -> Vec<(&'static str, &ParamGroup)> {
    let mut g = vec![("actor", &a.opt_actor), ("critic", &a.opt_critic)];
    if let Some(o) = &a.opt_grip {
        g.push(("grip", o));
    }
    if let Some(o) = &a.opt_bc {
        g.push(("bc", o));
    }
    g
}

impl Agent {
    /// Writes the checkpoint atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), Error> {
        let mut t: BTreeMap<String, (Vec<usize>, Vec<u8>)> = BTreeMap::new();
        for net in all_mlps(self) {
            for (name, v) in net.vars() {
                let data = v.as_tensor().flatten_all()?.to_vec1::<f32>()?;
                t.insert(format!("net.{name}"), (v.dims().to_vec(), f32_bytes(&data)));
            }
        }
        for (g, opt) in groups(self) {
            for (name, m) in opt.names.iter().zip(&opt.moments) {
                t.insert(
                    format!("adam.{g}.{name}.m"),
                    (vec![m.m.len()], f32_bytes(&m.m)),
                );
                t.insert(
                    format!("adam.{g}.{name}.v"),
                    (vec![m.v.len()], f32_bytes(&m.v)),
                );
            }
        }
        t.insert(
            "temperature.log_alpha".into(),
            (vec![1], f32_bytes(&[self.log_alpha])),
        );
        t.insert(
            "adam.alpha.m".into(),
            (vec![1], f32_bytes(&self.alpha_moments.m)),
        );
        t.insert(
            "adam.alpha.v".into(),
            (vec![1], f32_bytes(&self.alpha_moments.v)),
        );

        let mut meta: HashMap<String, String> = HashMap::new();
        meta.insert("format".into(), FORMAT.into());
        meta.insert("method".into(), self.cfg.method.as_str().into());
        meta.insert("config".into(), self.cfg.to_toml_string()?);
        meta.insert("updates".into(), self.counters.updates.to_string());
        meta.insert("bc_updates".into(), self.counters.bc_updates.to_string());
        meta.insert("env_steps".into(), self.counters.env_steps.to_string());
        meta.insert("alpha_t".into(), self.alpha_t.to_string());
        for (g, opt) in groups(self) {
            meta.insert(format!("adam_t.{g}"), opt.t.to_string());
        }
        meta.insert("rng_seed".into(), crate::rngstate::seed_hex(&self.rng));
        meta.insert("rng_word_pos".into(), self.rng.get_word_pos().to_string());
        meta.insert("checksum".into(), format!("{:016x}", checksum(&t)));

        let views = t
            .iter()
            .map(|(n, (shape, bytes))| {
                TensorView::new(Dtype::F32, shape.clone(), bytes)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| err(path, e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let tmp = path.with_extension("tmp");
        safetensors::serialize_to_file(views, Some(meta), &tmp)
            .map_err(|e| err(path, e.to_string()))?;
        std::fs::rename(&tmp, path).map_err(|e| Error::Io {
            path: path.to_path_buf(),
            source: e,
        })
    }

    /// Restores weights, optimiser moments, temperature, counters and RNG from `path` into
    /// this agent (built from the same config). Nothing is changed when the file is refused.
    pub fn load(&mut self, path: &Path) -> Result<(), Error> {
        let bytes = std::fs::read(path).map_err(|e| Error::Io {
            path: path.to_path_buf(),
            source: e,
        })?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| err(path, format!("corrupted (bad header): {e}")))?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| err(path, format!("corrupted: {e}")))?;
        let meta = header.metadata().clone().unwrap_or_default();
        let get = |k: &str| {
            meta.get(k)
                .ok_or_else(|| err(path, format!("missing metadata `{k}`")))
        };
        let num = |k: &str| -> Result<u64, Error> {
            get(k)?
                .parse::<u64>()
                .map_err(|_| err(path, format!("bad metadata `{k}`")))
        };
        if get("format")? != FORMAT {
            return Err(err(
                path,
                format!("format `{}`, expected `{FORMAT}`", get("format")?),
            ));
        }
        if get("method")? != self.cfg.method.as_str() {
            return Err(err(
                path,
                format!(
                    "made by method `{}`, this agent is `{}`",
                    get("method")?,
                    self.cfg.method.as_str()
                ),
            ));
        }
        // Read every tensor, check the checksum, then check names/shapes against this agent.
        let mut t: BTreeMap<String, (Vec<usize>, Vec<u8>)> = BTreeMap::new();
        for (name, view) in st.tensors() {
            if view.dtype() != Dtype::F32 {
                return Err(err(
                    path,
                    format!("tensor `{name}` is {:?}, expected F32", view.dtype()),
                ));
            }
            t.insert(name, (view.shape().to_vec(), view.data().to_vec()));
        }
        let want = get("checksum")?;
        let got = format!("{:016x}", checksum(&t));
        if *want != got {
            return Err(err(
                path,
                format!("corrupted: checksum {got} does not match the recorded {want}"),
            ));
        }
        let fetch = |name: &str, dims: &[usize]| -> Result<Vec<f32>, Error> {
            let (shape, b) = t
                .get(name)
                .ok_or_else(|| err(path, format!("missing tensor `{name}`")))?;
            if shape != dims {
                return Err(err(
                    path,
                    format!("tensor `{name}` has shape {shape:?}, this agent needs {dims:?}"),
                ));
            }
            Ok(b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect())
        };
        // Stage everything first so a refusal leaves the agent untouched.
        let mut nets = vec![];
        for net in all_mlps(self) {
            for (name, v) in net.vars() {
                let key = match average_source(&name) {
                    Some(src) if !t.contains_key(&format!("net.{name}")) => src,
                    _ => name,
                };
                nets.push((v.clone(), fetch(&format!("net.{key}"), v.dims())?));
            }
        }
        let mut moments = vec![];
        for (g, opt) in groups(self) {
            let mut ms = vec![];
            for (name, m) in opt.names.iter().zip(&opt.moments) {
                let n = m.m.len();
                ms.push((
                    fetch(&format!("adam.{g}.{name}.m"), &[n])?,
                    fetch(&format!("adam.{g}.{name}.v"), &[n])?,
                ));
            }
            moments.push((num(&format!("adam_t.{g}"))?, ms));
        }
        let log_alpha = fetch("temperature.log_alpha", &[1])?[0];
        let am = fetch("adam.alpha.m", &[1])?;
        let av = fetch("adam.alpha.v", &[1])?;
        let seed_hex = get("rng_seed")?;
        let seed = crate::rngstate::parse_seed_hex(seed_hex)
            .ok_or_else(|| err(path, "bad metadata `rng_seed`"))?;
        let word_pos = get("rng_word_pos")?
            .parse::<u128>()
            .map_err(|_| err(path, "bad metadata `rng_word_pos`"))?;
        let counters = crate::sac::Counters {
            updates: num("updates")?,
            bc_updates: num("bc_updates")?,
            env_steps: num("env_steps")?,
        };
        let alpha_t = num("alpha_t")?;

        // Commit.
        for (v, data) in nets {
            v.set(&Tensor::from_vec(data, v.shape(), &Device::Cpu)?)?;
        }
        let mut gs: Vec<&mut ParamGroup> = vec![&mut self.opt_actor, &mut self.opt_critic];
        gs.extend(self.opt_grip.iter_mut());
        gs.extend(self.opt_bc.iter_mut());
        for (opt, (tstep, ms)) in gs.into_iter().zip(moments) {
            opt.t = tstep;
            for (dst, (m, v)) in opt.moments.iter_mut().zip(ms) {
                dst.m = m;
                dst.v = v;
            }
        }
        self.log_alpha = log_alpha;
        self.alpha_moments.m = am;
        self.alpha_moments.v = av;
        self.alpha_t = alpha_t;
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::from_seed(seed);
        rng.set_word_pos(word_pos);
        self.rng = rng;
        self.counters = counters;
        self.invalidate_policy();
        Ok(())
    }
}
