//! Run folders that are never clobbered.
//!
//! `gains train --out DIR` claims DIR before any process starts:
//!
//! - DIR must be new, empty, or one of this project's run folders: it holds the marker
//!   [`MARKER`] (schema and run id), or, for folders made before the marker existed, a
//!   `config.toml` and nothing but what gains writes. Anything else (`/`, a folder of
//!   someone's files) is refused, and nothing is written into it.
//! - One run per folder: `DIR/.lock` is held with `flock(2)` for the whole run (released by
//!   the kernel when the process dies, however it dies) and names the owner's pid for the
//!   message a second run gets. A lock file left by a dead process is taken over.
//! - A folder that already holds a run is refused with its path named, unless `--resume`
//!   (continue it: nothing is cleared) or `--overwrite` (what gains wrote is moved into
//!   `DIR/.trash-<UTC time>`; nothing is deleted, files gains did not write stay where they
//!   are).
//! - Gains never writes through a symbolic link there: a run folder whose known files or
//!   folders are links, or that belongs to another user, is refused; the files the
//!   supervisor writes itself are opened with `O_NOFOLLOW`.
//!
//! Reading a run folder (`gains eval`, `gains status`) takes no lock.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

use agents::AgentConfig;
use anyhow::{Context, Result, bail};

/// Marks a folder as a gains run folder; holds [`SCHEMA`] and the run id.
pub const MARKER: &str = ".gains-run";
/// Held (flock) by the run that owns the folder; holds its pid.
pub const LOCK: &str = ".lock";
pub const SCHEMA: &str = "gains-run-folder-1";
/// `--overwrite` moves an earlier run into `<out>/.trash-<UTC time>`.
pub const TRASH_PREFIX: &str = ".trash-";

/// Everything gains writes at the top of a run folder (the processes of `gains train`, the
/// in-process trainer, `gains eval --curve`).
pub const KNOWN: &[&str] = &[
    "config.toml",
    "config.toml.tmp",
    "checkpoints",
    "buffers",
    "logs",
    "metrics.csv",
    "events.csv",
    "operator.csv",
    "summary.json",
    "curve.csv",
    "eval.csv",
    "resume.json",
    "resume.json.tmp",
    "latency_loop.bin",
    "latency_actor.bin",
    "latency_weights.bin",
];

/// Known folders; gains writes only plain files into them.
const KNOWN_DIRS: &[&str] = &["checkpoints", "buffers", "logs"];

/// What `gains train` may do with a folder that already holds a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Claim {
    /// Only a new or empty folder (the default).
    New,
    /// Continue the run in it (`--resume`): nothing is cleared.
    Resume,
    /// Start over (`--overwrite`): the earlier run is moved aside, not deleted.
    Overwrite,
}

/// A claimed run folder: the lock is held until this is dropped.
#[derive(Debug)]
pub struct RunFolder {
    /// The folder held a run that this one continues (`Claim::Resume`).
    pub resumed: bool,
    lock: File,
}

impl Drop for RunFolder {
    fn drop(&mut self) {
        // No pid left behind after a clean end; the kernel drops the flock with the file.
        let _ = self.lock.set_len(0);
    }
}

/// What a folder holds, judged by its top-level names.
#[derive(Debug, PartialEq, Eq)]
enum Contents {
    Missing,
    /// Nothing, or only the marker, the lock and earlier runs moved aside.
    Empty,
    /// This project's run folder; `data`: it holds something a run wrote.
    Run {
        data: bool,
    },
    /// Someone else's folder (a few of its names, for the message).
    Foreign(Vec<String>),
}

fn is_bookkeeping(name: &str) -> bool {
    name == MARKER || name == LOCK || name.starts_with(TRASH_PREFIX)
}

fn inspect(dir: &Path) -> Result<Contents> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Contents::Missing),
        Err(e) => return Err(e).with_context(|| format!("reading {}", dir.display())),
    };
    let mut names = vec![];
    for e in entries {
        let e = e.with_context(|| format!("reading {}", dir.display()))?;
        names.push(e.file_name().to_string_lossy().into_owned());
    }
    names.sort();
    let marked = names.iter().any(|n| n == MARKER);
    let data = names.iter().any(|n| KNOWN.contains(&n.as_str()));
    let foreign: Vec<String> = names
        .iter()
        .filter(|n| !is_bookkeeping(n) && !KNOWN.contains(&n.as_str()))
        .cloned()
        .collect();
    Ok(if marked {
        if data {
            Contents::Run { data: true }
        } else {
            Contents::Empty
        }
    } else if !data && foreign.is_empty() {
        Contents::Empty
    } else if foreign.is_empty() && names.iter().any(|n| n == "config.toml") {
        // Made before the marker existed: config.toml and only what gains writes.
        Contents::Run { data: true }
    } else {
        Contents::Foreign(foreign.into_iter().take(5).collect())
    })
}

fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() }
}

fn check_owner(path: &Path, meta: &std::fs::Metadata) -> Result<()> {
    if meta.uid() != euid() {
        bail!(
            "{} belongs to user id {}, not to you (user id {}): gains writes only into run \
             folders of the user it runs as; choose another --out",
            path.display(),
            meta.uid(),
            euid()
        );
    }
    Ok(())
}

/// Refuses a run folder where a name gains writes is a symbolic link (or another user's).
fn check_no_links(dir: &Path) -> Result<()> {
    let link = |p: &Path| {
        anyhow::anyhow!(
            "{} is a symbolic link: gains never writes through links in a run folder; remove \
             it or choose another --out",
            p.display()
        )
    };
    for name in KNOWN.iter().chain(&[MARKER, LOCK]) {
        let p = dir.join(name);
        let Ok(m) = std::fs::symlink_metadata(&p) else {
            continue;
        };
        if m.file_type().is_symlink() {
            return Err(link(&p));
        }
        if KNOWN_DIRS.contains(name) && m.is_dir() {
            check_owner(&p, &m)?;
            for e in std::fs::read_dir(&p).with_context(|| format!("reading {}", p.display()))? {
                let e = e?;
                if e.file_type()?.is_symlink() {
                    return Err(link(&e.path()));
                }
            }
        }
    }
    Ok(())
}

/// Opens a file of a run folder for writing without following a symbolic link (`ELOOP` if
/// `path` is one): truncated, or appended to.
pub fn open_nofollow(path: &Path, append: bool) -> std::io::Result<File> {
    let mut o = OpenOptions::new();
    o.create(true).custom_flags(libc::O_NOFOLLOW).mode(0o644);
    if append {
        o.append(true);
    } else {
        o.write(true).truncate(true);
    }
    o.open(path).map_err(|e| {
        if e.raw_os_error() == Some(libc::ELOOP) {
            std::io::Error::other(format!(
                "{} is a symbolic link: gains does not write through it",
                path.display()
            ))
        } else {
            e
        }
    })
}

/// `std::fs::write` for a run folder's files, not following a symbolic link.
pub fn write_nofollow(path: &Path, bytes: impl AsRef<[u8]>) -> Result<()> {
    open_nofollow(path, false)
        .and_then(|mut f| f.write_all(bytes.as_ref()))
        .with_context(|| format!("writing {}", path.display()))
}

fn pid_in(text: &str) -> Option<u32> {
    text.split_whitespace().next()?.parse().ok()
}

fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    pid > 0 && unsafe { libc::kill(pid as i32, 0) } == 0
}

/// Takes `<dir>/.lock` (flock, exclusive, not waiting) and writes this process's pid in it.
fn take_lock(dir: &Path) -> Result<File> {
    let path = dir.join(LOCK);
    let mut f = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o644)
        .custom_flags(libc::O_NOFOLLOW)
        .open(&path)
        .map_err(|e| {
            if e.raw_os_error() == Some(libc::ELOOP) {
                anyhow::anyhow!(
                    "{} is a symbolic link: gains never writes through links in a run folder",
                    path.display()
                )
            } else {
                anyhow::Error::new(e).context(format!("opening {}", path.display()))
            }
        })?;
    // SAFETY: flock on a descriptor this function owns.
    if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let err = std::io::Error::last_os_error();
        if err.raw_os_error() != Some(libc::EWOULDBLOCK) {
            return Err(err).with_context(|| format!("locking {}", path.display()));
        }
        let mut text = String::new();
        let _ = f.read_to_string(&mut text);
        let who = pid_in(&text).map_or("another gains process".to_string(), |p| {
            format!("gains process {p}")
        });
        bail!(
            "{} is in use: {who} holds its lock ({}); two runs cannot share a run folder. Wait \
             for that run to end, stop it, or choose another --out",
            dir.display(),
            path.display()
        );
    }
    let mut old = String::new();
    let _ = f.read_to_string(&mut old);
    if let Some(p) = pid_in(&old).filter(|&p| p != std::process::id()) {
        let state = if alive(p) {
            "which no longer holds it"
        } else {
            "which is no longer running"
        };
        eprintln!(
            "gains: {} named process {p}, {state}: taking the stale lock over",
            path.display()
        );
    }
    f.set_len(0)?;
    f.rewind()?;
    writeln!(f, "{}", std::process::id())?;
    f.flush()?;
    Ok(f)
}

/// The run id recorded in a folder's marker, if any.
pub fn marker_run_id(dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(dir.join(MARKER)).ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix("run_id = "))?
        .trim()
        .parse()
        .ok()
}

fn write_marker(dir: &Path, run_id: u64) -> Result<()> {
    write_nofollow(
        &dir.join(MARKER),
        format!(
            "# A gains run folder: `gains train` refuses to write into a non-empty folder \
             without this file.\nschema = \"{SCHEMA}\"\nrun_id = {run_id}\n"
        ),
    )
}

/// `YYYYMMDDTHHMMSSZ` of now (UTC).
fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = ((secs / 86_400) as i64, secs % 86_400);
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// Moves what gains wrote in `dir` into a new `dir/.trash-<time>`; returns that folder.
fn move_aside(dir: &Path) -> Result<PathBuf> {
    let stamp = utc_stamp();
    let mut trash = dir.join(format!("{TRASH_PREFIX}{stamp}"));
    let mut n = 1;
    while std::fs::symlink_metadata(&trash).is_ok() {
        n += 1;
        trash = dir.join(format!("{TRASH_PREFIX}{stamp}-{n}"));
    }
    std::fs::create_dir(&trash).with_context(|| format!("creating {}", trash.display()))?;
    for name in KNOWN {
        let from = dir.join(name);
        if std::fs::symlink_metadata(&from).is_ok() {
            std::fs::rename(&from, trash.join(name))
                .with_context(|| format!("moving {} into {}", from.display(), trash.display()))?;
        }
    }
    Ok(trash)
}

/// Claims `out` for a run (see the module documentation). Nothing is written into a folder
/// that is refused.
pub fn claim(out: &Path, how: Claim, run_id: u64) -> Result<RunFolder> {
    match std::fs::symlink_metadata(out) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", out.display())),
        Ok(m) if m.file_type().is_symlink() => bail!(
            "--out {} is a symbolic link: name the folder itself",
            out.display()
        ),
        Ok(m) if !m.is_dir() => bail!("--out {} exists and is not a folder", out.display()),
        Ok(m) => check_owner(out, &m)?,
    }
    let foreign = |names: &[String]| {
        anyhow::anyhow!(
            "--out {} is not empty and is not a gains run folder (no {MARKER}; it holds {}): \
             gains writes only into a new or empty folder or one of its own run folders; \
             choose another --out",
            out.display(),
            names.join(", ")
        )
    };
    // Judged before anything is written, then again under the lock.
    if let Contents::Foreign(names) = inspect(out)? {
        return Err(foreign(&names));
    }
    // From here on a refusal drops the folder, which empties the lock file again.
    let mut folder = RunFolder {
        resumed: false,
        lock: take_lock(out)?,
    };
    let contents = inspect(out)?;
    if let Contents::Foreign(names) = &contents {
        return Err(foreign(names));
    }
    check_no_links(out)?;
    let held = contents == Contents::Run { data: true };
    match (held, how) {
        (false, Claim::Resume) => bail!(
            "--resume: {} holds no run to continue (start it without --resume)",
            out.display()
        ),
        (false, _) => {}
        (true, Claim::New) => bail!(
            "{} already holds a run{}: pass --resume to continue it, --overwrite to start over \
             (the earlier run is moved into {}/{TRASH_PREFIX}<time>, nothing is deleted), or \
             choose another --out",
            out.display(),
            marker_run_id(out).map_or(String::new(), |id| format!(" (run id {id})")),
            out.display()
        ),
        (true, Claim::Resume) => folder.resumed = true,
        (true, Claim::Overwrite) => {
            let trash = move_aside(out)?;
            eprintln!(
                "gains: moved the earlier run in {} aside into {} (delete it when it is no \
                 longer needed)",
                out.display(),
                trash.display()
            );
        }
    }
    // A resumed run keeps the id it was started with (a folder from before the marker
    // gets one).
    if !folder.resumed || marker_run_id(out).is_none() {
        write_marker(out, run_id)?;
    }
    Ok(folder)
}

/// What a checkpoint's header records, read without loading its tensors.
#[derive(Debug, Default)]
pub struct CheckpointInfo {
    /// The agent configuration the weights were trained with (`None`: written before
    /// checkpoints recorded it).
    pub config: Option<AgentConfig>,
    pub env_steps: Option<u64>,
}

/// Reads the metadata of a safetensors checkpoint (`agents::Agent::save`).
pub fn checkpoint_info(path: &Path) -> Result<CheckpointInfo> {
    let bad = |m: &str| anyhow::anyhow!("checkpoint {} is unreadable: {m}", path.display());
    let mut f = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let len = f.metadata()?.len();
    let mut n = [0u8; 8];
    f.read_exact(&mut n)
        .map_err(|_| bad("shorter than its header"))?;
    let n = u64::from_le_bytes(n);
    if n > len.saturating_sub(8) || n > 256 << 20 {
        return Err(bad("bad header length"));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header)
        .map_err(|_| bad("truncated header"))?;
    let v: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| bad(&format!("bad header ({e})")))?;
    let meta = &v["__metadata__"];
    let num = |k: &str| meta[k].as_str().and_then(|s| s.parse().ok());
    let config = match meta["config"].as_str() {
        Some(t) => Some(
            AgentConfig::from_toml_str(t)
                .map_err(|e| bad(&format!("its recorded configuration: {e}")))?,
        ),
        None => None,
    };
    Ok(CheckpointInfo {
        config,
        env_steps: num("env_steps"),
    })
}

/// `key = value` pairs of a table, nested tables as `table.key`.
fn walk(prefix: &str, t: &toml::Table, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in t {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => walk(&key, t, out),
            v => out.push((key, v.clone())),
        }
    }
}

/// [`walk`] of an agent config.
fn flat(cfg: &AgentConfig) -> Result<Vec<(String, toml::Value)>> {
    let t: toml::Table = toml::from_str(&cfg.to_toml_string()?)?;
    let mut out = vec![];
    walk("", &t, &mut out);
    Ok(out)
}

fn show(v: Option<&toml::Value>) -> String {
    match v {
        None => "unset".into(),
        Some(toml::Value::Array(a)) if a.len() > 4 => format!("[{} values]", a.len()),
        Some(v) => v.to_string(),
    }
}

/// The keys on which two agent configs differ, as `key (checkpoint X, <other> Y)`.
pub fn differences(ckpt: &AgentConfig, file: &AgentConfig, other: &str) -> Result<Vec<String>> {
    let (a, b) = (flat(ckpt)?, flat(file)?);
    let mut keys: Vec<&String> = a.iter().chain(&b).map(|(k, _)| k).collect();
    keys.sort();
    keys.dedup();
    let get = |v: &'_ [(String, toml::Value)], k: &str| -> Option<toml::Value> {
        v.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone())
    };
    Ok(keys
        .into_iter()
        .filter_map(|k| {
            let (x, y) = (get(&a, k), get(&b, k));
            (x != y).then(|| {
                format!(
                    "{k} (checkpoint {}, {other} {})",
                    show(x.as_ref()),
                    show(y.as_ref())
                )
            })
        })
        .collect())
}

/// The configuration to evaluate checkpoint `ck` with: the one it records. What the run's
/// config.toml `[agent]` (`file`) sets must agree with it; a disagreement is refused with the
/// keys named (keys the file leaves out are the checkpoint's). A snapshot taken before the
/// observation normalisation was fitted keeps its own (none). A checkpoint that records no
/// configuration (older files) is evaluated with `file`, with a warning.
pub fn eval_config(run: &Path, ck: &Path, file: &toml::Table) -> Result<AgentConfig> {
    let parsed = AgentConfig::from_toml_str(&file.to_string())
        .with_context(|| format!("the [agent] section of {}/config.toml", run.display()))?;
    let info = checkpoint_info(ck)?;
    let Some(own) = info.config else {
        eprintln!(
            "gains: warning: {} records no configuration (written before checkpoints did): \
             evaluating it with {}/config.toml",
            ck.display(),
            run.display()
        );
        return Ok(parsed);
    };
    let mut present = vec![];
    flat_keys("", file, &mut present);
    if own.obs_scale.is_empty() {
        // Saved before the normalisation was fitted (an early snapshot): its own is none.
        present.retain(|k| k != "obs_shift" && k != "obs_scale");
    }
    let diff: Vec<String> = differences(&own, &parsed, "config.toml")?
        .into_iter()
        .filter(|d| {
            present
                .iter()
                .any(|k| d.split(' ').next() == Some(k.as_str()))
        })
        .collect();
    if !diff.is_empty() {
        bail!(
            "{}/config.toml disagrees with the checkpoint {} on {}: {}. The checkpoint's \
             weights were trained with its own configuration, and evaluating them with another \
             gives a wrong answer: restore the run's own config.toml",
            run.display(),
            ck.display(),
            if diff.len() == 1 {
                "one key".to_string()
            } else {
                format!("{} keys", diff.len())
            },
            diff.join("; ")
        );
    }
    Ok(own)
}

fn flat_keys(prefix: &str, t: &toml::Table, out: &mut Vec<String>) {
    let mut pairs = vec![];
    walk(prefix, t, &mut pairs);
    out.extend(pairs.into_iter().map(|(k, _)| k));
}

/// The last `updates` value `metrics.csv` records (its first column), if any row.
pub fn recorded_updates(run: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(run.join("metrics.csv")).ok()?;
    text.lines()
        .skip(1)
        .filter_map(|l| l.split(',').next()?.trim().parse::<u64>().ok())
        .max()
}

/// `step_<N>.safetensors` snapshots in `<run>/checkpoints`.
fn snapshots(run: &Path) -> usize {
    std::fs::read_dir(run.join("checkpoints")).map_or(0, |d| {
        d.filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with("step_"))
            .count()
    })
}

/// The base of a resumed run's configuration: `<out>/config.toml` as it is.
pub fn resume_base(out: &Path) -> Result<shm_schema::config::RunConfig> {
    let path = out.join("config.toml");
    if std::fs::symlink_metadata(&path).is_ok_and(|m| m.file_type().is_symlink()) {
        bail!(
            "--resume: {} is a symbolic link: gains never reads a run's configuration through \
             a link",
            path.display()
        );
    }
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "--resume: reading {} (is {} a run folder?)",
            path.display(),
            out.display()
        )
    })?;
    let table: toml::Table =
        toml::from_str(&text).with_context(|| format!("--resume: parsing {}", path.display()))?;
    if table.contains_key("train") {
        bail!(
            "--resume: {} was trained in-process (gains train --in-process), which cannot \
             continue a run; use --overwrite to start over",
            out.display()
        );
    }
    shm_schema::config::RunConfig::parse(&text)
        .map_err(|e| anyhow::anyhow!("--resume: {}: {e}", path.display()))
}

/// Checks that the run in `out` can go on with `cfg` and returns the environment steps its
/// checkpoint already holds: the checkpoint is there (or the run has no progress to lose),
/// readable, made with the same agent and run settings, and short of `[run] steps`.
pub fn resume_check(
    out: &Path,
    stored: &shm_schema::config::RunConfig,
    cfg: &shm_schema::config::RunConfig,
    agent: &AgentConfig,
) -> Result<u64> {
    let r = |c: &shm_schema::config::RunConfig| {
        [
            ("task", c.run.task.clone()),
            ("method", c.run.method.clone()),
            ("seed", c.run.seed.to_string()),
            ("reward", c.run.reward.clone()),
            ("spread", c.run.spread.clone()),
        ]
    };
    let mut changed: Vec<String> = r(stored)
        .into_iter()
        .zip(r(cfg))
        .filter(|(a, b)| a.1 != b.1)
        .map(|(a, b)| format!("[run] {} ({} in the run, {} now)", a.0, a.1, b.1))
        .collect();
    // The buffers hold the run's own demonstrations (or none): others cannot join them.
    if stored.learner.demos != cfg.learner.demos {
        let show = |d: &Option<PathBuf>| {
            d.as_ref()
                .map_or("none".into(), |p| p.display().to_string())
        };
        changed.push(format!(
            "[learner] demos ({} in the run, {} now)",
            show(&stored.learner.demos),
            show(&cfg.learner.demos)
        ));
    }
    if !changed.is_empty() {
        bail!(
            "--resume: {} cannot continue with other settings: {}",
            out.display(),
            changed.join("; ")
        );
    }
    let ck = out.join("checkpoints").join("latest.safetensors");
    if !ck.exists() {
        let updates = recorded_updates(out).filter(|&u| u > 0);
        let snaps = snapshots(out);
        if updates.is_some() || snaps > 0 {
            bail!(
                "--resume: {} has made progress ({}) but its checkpoint {} is missing: the \
                 learner would start over from random weights. Restore the checkpoint, or \
                 start over with --overwrite (the run is moved aside)",
                out.display(),
                match updates {
                    Some(u) => format!("metrics.csv records {u} updates"),
                    None => format!("{snaps} policy snapshots"),
                },
                ck.display()
            );
        }
        return Ok(0);
    }
    let info = checkpoint_info(&ck).context("--resume")?;
    if let Some(own) = &info.config {
        let diff = differences(own, agent, "now")?;
        if !diff.is_empty() {
            bail!(
                "--resume: the agent configuration differs from the one {} was trained with: \
                 {}",
                ck.display(),
                diff.join("; ")
            );
        }
    }
    // Every tensor and the checksum, before any process relies on it.
    let mut probe = agents::Agent::new(agent)?;
    probe
        .load(&ck)
        .map_err(|e| anyhow::anyhow!("--resume: {e}"))?;
    let done = info.env_steps.unwrap_or(0);
    if done >= cfg.run.steps {
        bail!(
            "--resume: {} already holds {done} of the {} environment steps asked for: pass \
             a larger --steps to train on",
            out.display(),
            cfg.run.steps
        );
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gains-rf-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn the_utc_stamp_is_a_calendar_time() {
        let s = utc_stamp();
        assert_eq!(s.len(), 16, "{s}");
        assert!(s.starts_with("20") && s.ends_with('Z') && s.as_bytes()[8] == b'T');
    }

    #[test]
    fn folders_are_judged_by_their_names() {
        let d = scratch("inspect");
        assert_eq!(inspect(&d).unwrap(), Contents::Missing);
        std::fs::create_dir_all(&d).unwrap();
        assert_eq!(inspect(&d).unwrap(), Contents::Empty);
        std::fs::write(d.join(LOCK), "1\n").unwrap();
        assert_eq!(inspect(&d).unwrap(), Contents::Empty);
        std::fs::write(d.join("notes.txt"), "mine").unwrap();
        assert!(matches!(inspect(&d).unwrap(), Contents::Foreign(n) if n == ["notes.txt"]));
        // A run folder from before the marker: config.toml and gains' own names only.
        std::fs::remove_file(d.join("notes.txt")).unwrap();
        std::fs::write(d.join("config.toml"), "").unwrap();
        std::fs::create_dir(d.join("checkpoints")).unwrap();
        assert_eq!(inspect(&d).unwrap(), Contents::Run { data: true });
        // Marked: someone's notes beside the run do not make it foreign.
        std::fs::write(d.join(MARKER), "").unwrap();
        std::fs::write(d.join("notes.txt"), "mine").unwrap();
        assert_eq!(inspect(&d).unwrap(), Contents::Run { data: true });
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn differences_name_the_keys_and_both_values() {
        let a = AgentConfig::default();
        let mut b = a.clone();
        b.hidden = 64;
        b.ablation.distributional = false;
        b.obs_shift = vec![0.0; 18];
        b.obs_scale = vec![1.0; 18];
        let d = differences(&a, &b, "config.toml").unwrap();
        assert_eq!(d.len(), 4, "{d:?}");
        assert!(d.contains(&"hidden (checkpoint 256, config.toml 64)".to_string()));
        assert!(d.iter().any(|s| s.starts_with("ablation.distributional")));
        assert!(d.iter().any(|s| s.contains("[18 values]")), "{d:?}");
        assert!(differences(&a, &a, "now").unwrap().is_empty());
    }

    #[test]
    fn metrics_rows_give_the_recorded_updates() {
        let d = scratch("metrics");
        std::fs::create_dir_all(&d).unwrap();
        assert_eq!(recorded_updates(&d), None);
        std::fs::write(d.join("metrics.csv"), "updates,env_steps\n").unwrap();
        assert_eq!(recorded_updates(&d), None);
        std::fs::write(d.join("metrics.csv"), "updates,env_steps\n50,90\n100,120\n").unwrap();
        assert_eq!(recorded_updates(&d), Some(100));
        let _ = std::fs::remove_dir_all(&d);
    }
}
