//! `gains experiment FILE`: an experiment file's grid (tasks x methods x variants x seeds),
//! each cell a child `gains train --in-process` in its own run folder under the experiment's
//! out folder, up to `--jobs` at once. Finished cells are skipped, so a stopped experiment
//! continues where it stopped; a cell stopped part-way continues from its last resume
//! point (`gains train --in-process --resume`: the first episode start after each
//! evaluation; exactly as if it had not stopped). At the end `gains report` runs on what is
//! there.
//!
//! The out folder (`runs/experiments/<name>/`, `--quick`: `runs/experiments/<name>-quick/`):
//!
//! - `.gains-experiment`: which experiment (and preset) the folder belongs to; another
//!   experiment's folder is refused. `.experiment.lock`: held (flock) while one runs.
//! - `experiment.toml`: a copy of the file the last run read.
//! - `runs/<task>-<method>-<variant>-s<seed>/`: the cells' run folders (`gains train`'s).
//! - `logs/<cell>.log`: each cell's output.
//! - `results.md`, `curves/`, `plots/`: `gains report`'s.
//!
//! A cell is finished when its run folder holds the final checkpoint
//! (`checkpoints/latest.safetensors`, written after the last evaluation) and its `eval.csv`
//! reaches the cell's steps; a finished run of fewer steps than the cell's is trained on from
//! its last resume point (so raising an experiment's `steps` reruns nothing). A run folder
//! whose `config.toml` disagrees with the cell (another task, method, seed, evaluation or
//! agent setting, or more steps) is refused before anything runs, and nothing in it is
//! touched.

use std::collections::{BTreeMap, VecDeque};
use std::io::{BufRead, Write};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use agents::Method;
use anyhow::{Context, Result, bail};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use serde::Deserialize;
use simhost::TaskId;

/// The automated operators an experiment may use (a person needs real time).
const OPERATORS: [&str; 5] = [
    "rule",
    "none",
    "sim-ideal",
    "sim-consistent",
    "sim-inconsistent",
];

/// Marks an experiment's out folder (see the module documentation).
pub const MARKER: &str = ".gains-experiment";
pub const SCHEMA: &str = "gains-experiment-1";
const LOCK: &str = ".experiment.lock";

/// The default `--jobs`: two concurrent in-process runs serve this 2-core machine better than
/// one (docs/experiments/2026-12-22-experiment-jobs.md: the smoke grid in 73 s against 123 s
/// with one, 84 s with three).
pub const DEFAULT_JOBS: usize = 2;

#[derive(clap::Args)]
pub struct ExperimentArgs {
    /// The experiment file (experiments/<name>.toml).
    pub file: PathBuf,
    /// The file's `[quick]` preset (fewer steps and trials), in a folder of its own.
    #[arg(long)]
    pub quick: bool,
    /// Runs at once (default: what this 2-core machine serves best, measured).
    #[arg(long, default_value_t = DEFAULT_JOBS)]
    pub jobs: usize,
    /// Out folder (default runs/experiments/<name>/, with --quick runs/experiments/<name>-quick/).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Say what would run and what is finished, run nothing.
    #[arg(long)]
    pub dry_run: bool,
    /// For a file with `runs_from`: that experiment's out folder (default its default).
    #[arg(long)]
    pub runs: Option<PathBuf>,
}

// ---------------------------------------------------------------------------------------
// The experiment file.

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FileDecl {
    name: Option<String>,
    description: Option<String>,
    tasks: Vec<String>,
    methods: Vec<String>,
    seeds: Vec<u64>,
    steps: StepsDecl,
    eval_every: StepsDecl,
    eval_trials: Option<u32>,
    operator: Option<String>,
    warmup: Option<u64>,
    utd: Option<u32>,
    /// `[demos]`: task = a folder of `gains demos` (relative to this file), for every cell
    /// of that task (`train --demos`).
    demos: Option<BTreeMap<String, PathBuf>>,
    /// Sliding window of the plotted curves, in evaluation points.
    smooth: Option<usize>,
    #[serde(default)]
    variant: Vec<VariantDecl>,
    quick: Option<QuickDecl>,
    paper: Option<PaperDecl>,
    paper_violations: Option<BTreeMap<String, f64>>,
    /// Also evaluate each finished run's final checkpoint under the task's disturbance.
    disturb_trials: Option<u32>,
    paper_robustness: Option<PaperDecl>,
    value_distribution: Option<ValueDistDecl>,
}

/// `[value_distribution]`: the runs keep their whole agent at `stages` (env steps), and the
/// report draws every critic's atoms there at `states` fixed states (the paper's figure
/// "Distributional Q-value Estimates at Different Stages of Training").
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValueDistDecl {
    pub stages: Vec<u64>,
    /// The first observations of this many evaluation episodes (default 4).
    pub states: Option<u32>,
}

/// An experiment on another one's run folders (`runs_from`): its final checkpoints
/// evaluated under the tasks' disturbances, no training.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DerivedDecl {
    name: Option<String>,
    description: Option<String>,
    /// The experiment file whose runs are evaluated (relative to this file).
    runs_from: PathBuf,
    /// Trials per run under disturbance (default: the paper's 100).
    disturb_trials: Option<u32>,
    paper_robustness: Option<PaperDecl>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum StepsDecl {
    All(u64),
    PerTask(BTreeMap<String, u64>),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct VariantDecl {
    name: String,
    label: Option<String>,
    /// The methods it applies to (default: all of the experiment's).
    methods: Option<Vec<String>>,
    #[serde(default)]
    agent: toml::Table,
    #[serde(default)]
    ablation: toml::Table,
    /// Another automated operator than the experiment's, for this variant's cells.
    operator: Option<String>,
    /// `[teleop.sim]` overrides of the simulated operator for this variant's cells
    /// (`train --operator-sim`).
    #[serde(default)]
    operator_sim: shm_schema::config::SimOperatorOverrides,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct QuickDecl {
    steps: Option<StepsDecl>,
    eval_every: Option<StepsDecl>,
    eval_trials: Option<u32>,
    warmup: Option<u64>,
    seeds: Option<Vec<u64>>,
    tasks: Option<Vec<String>>,
    methods: Option<Vec<String>>,
    value_distribution: Option<ValueDistDecl>,
}

#[derive(Deserialize)]
struct PaperDecl {
    /// Where the figures come from (shown under the tables).
    note: Option<String>,
    /// `"task.method" = success %` or `"task.method.variant" = success %`.
    #[serde(flatten)]
    success: BTreeMap<String, f64>,
}

/// A named set of `[agent]` overrides.
#[derive(Clone, Debug)]
pub struct Variant {
    pub name: String,
    pub label: String,
    /// The methods it applies to (`None`: all).
    pub methods: Option<Vec<Method>>,
    /// What `--agent` gets (the `[agent]` keys, `[ablation]` as a table of it).
    pub overrides: toml::Table,
    /// The variant's operator (`None`: the experiment's).
    pub operator: Option<String>,
    /// Its simulated operator's overrides (default: none).
    pub operator_sim: shm_schema::config::SimOperatorOverrides,
}

impl Variant {
    pub fn agent_toml(&self) -> Result<String> {
        Ok(toml::to_string(&self.overrides)?)
    }
}

/// An experiment file, resolved (with `--quick` applied).
#[derive(Clone, Debug)]
pub struct Spec {
    pub name: String,
    pub description: String,
    pub file: PathBuf,
    pub quick: bool,
    pub out: PathBuf,
    /// Where the cells' run folders are: `<out>/runs`, or the `runs_from` experiment's.
    pub runs_root: PathBuf,
    /// Whether this experiment trains its cells (false: `runs_from`, evaluation only).
    pub trains: bool,
    /// Trials of the robustness evaluation (the final checkpoint under disturbance).
    pub disturb_trials: Option<u32>,
    pub paper_robustness: BTreeMap<String, f64>,
    pub paper_robustness_note: Option<String>,
    pub tasks: Vec<TaskId>,
    pub methods: Vec<Method>,
    pub seeds: Vec<u64>,
    pub variants: Vec<Variant>,
    steps: BTreeMap<String, u64>,
    eval_every: BTreeMap<String, u64>,
    pub eval_trials: u32,
    /// An automated operator: `rule`, `none` or a simulated person (`sim-*`).
    pub operator: String,
    pub warmup: Option<u64>,
    pub utd: Option<u32>,
    /// Demonstrations by task (`train --demos`), absolute.
    pub demos: std::collections::HashMap<TaskId, PathBuf>,
    pub smooth: usize,
    pub paper_note: Option<String>,
    /// Final success in %, by `task.method` or `task.method.variant`.
    pub paper: BTreeMap<String, f64>,
    /// Total training safety violations, same keys.
    pub paper_violations: BTreeMap<String, f64>,
    /// Stages and states of the value-distribution figure (`None`: none).
    pub value_distribution: Option<ValueDistDecl>,
}

/// One run of the grid.
#[derive(Clone, Debug)]
pub struct Cell {
    pub task: TaskId,
    pub method: Method,
    pub variant: usize,
    pub seed: u64,
    pub steps: u64,
}

fn parse_tasks(names: &[String], file: &Path) -> Result<Vec<TaskId>> {
    names
        .iter()
        .map(|n| {
            n.parse::<TaskId>()
                .map_err(|e| anyhow::anyhow!("{}: tasks: {e}", file.display()))
        })
        .collect()
}

fn parse_methods(names: &[String], file: &Path) -> Result<Vec<Method>> {
    names
        .iter()
        .map(|n| {
            n.parse::<Method>()
                .map_err(|e| anyhow::anyhow!("{}: methods: {e}", file.display()))
        })
        .collect()
}

fn steps_map(
    what: &str,
    d: &StepsDecl,
    tasks: &[TaskId],
    file: &Path,
) -> Result<BTreeMap<String, u64>> {
    let mut m = BTreeMap::new();
    match d {
        StepsDecl::All(n) => {
            for t in tasks {
                m.insert(t.name().to_string(), *n);
            }
        }
        StepsDecl::PerTask(per) => {
            for k in per.keys() {
                k.parse::<TaskId>()
                    .map_err(|e| anyhow::anyhow!("{}: {what}: {e}", file.display()))?;
            }
            for t in tasks {
                let n = per.get(t.name()).with_context(|| {
                    format!("{}: {what} names no count for {}", file.display(), t.name())
                })?;
                m.insert(t.name().to_string(), *n);
            }
        }
    }
    if let Some((t, _)) = m.iter().find(|(_, n)| **n == 0) {
        bail!("{}: {what} for {t} must be positive", file.display());
    }
    Ok(m)
}

fn default_out(name: &str, quick: bool) -> PathBuf {
    PathBuf::from("runs/experiments").join(if quick {
        format!("{name}-quick")
    } else {
        name.to_string()
    })
}

/// The robustness evaluation's env seed: the run seed plus this (apart from the training
/// seeds and from the trainer's evaluation at `seed + 1_000_003`).
pub const DISTURB_SEED_OFFSET: u64 = 2_000_003;

/// The experiment's name: the file's `name`, else its stem.
fn name_of(file: &Path, name: &Option<String>) -> Result<String> {
    let name = match name {
        Some(n) => n.clone(),
        None => file
            .file_stem()
            .and_then(|s| s.to_str())
            .context("the experiment file has no name")?
            .to_string(),
    };
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        bail!(
            "{}: name {name:?}: use letters, digits, - and _ only",
            file.display()
        );
    }
    Ok(name)
}

impl Spec {
    /// Reads and checks an experiment file (every cell's agent configuration is built, so an
    /// unknown `[agent]` key or a bad value is an error here, naming the variant).
    pub fn load(file: &Path, quick: bool, out: Option<PathBuf>) -> Result<Self> {
        Self::load_with(file, quick, out, None)
    }

    /// As [`Spec::load`]; `runs`: the out folder of a `runs_from` experiment (default its
    /// own default).
    pub fn load_with(
        file: &Path,
        quick: bool,
        out: Option<PathBuf>,
        runs: Option<PathBuf>,
    ) -> Result<Self> {
        let text =
            std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
        let table: toml::Table = toml::from_str(&text)
            .with_context(|| format!("{} is not a valid experiment file", file.display()))?;
        if table.contains_key("runs_from") {
            let d: DerivedDecl = toml::from_str(&text)
                .with_context(|| format!("{} is not a valid experiment file", file.display()))?;
            let name = name_of(file, &d.name)?;
            let base_file = file.parent().unwrap_or(Path::new(".")).join(&d.runs_from);
            let base = Self::load(&base_file, quick, runs)
                .with_context(|| format!("{}: runs_from", file.display()))?;
            let trials = d.disturb_trials.unwrap_or(100);
            crate::validate::at_least_one("disturb_trials", trials.into())?;
            let mut spec = Self {
                name: name.clone(),
                description: d.description.unwrap_or_default(),
                file: file.to_path_buf(),
                out: out.unwrap_or_else(|| default_out(&name, quick)),
                runs_root: base.out.join("runs"),
                trains: false,
                disturb_trials: Some(trials),
                paper_robustness: BTreeMap::new(),
                paper_robustness_note: None,
                paper: BTreeMap::new(),
                paper_violations: BTreeMap::new(),
                paper_note: None,
                value_distribution: None,
                ..base
            };
            if let Some(p) = d.paper_robustness {
                spec.paper_robustness = p.success;
                spec.paper_robustness_note = p.note;
            }
            spec.check_paper_keys(None)?;
            return Ok(spec);
        }
        let decl: FileDecl = toml::from_str(&text)
            .with_context(|| format!("{} is not a valid experiment file", file.display()))?;
        let name = name_of(file, &decl.name)?;
        let q = match (&decl.quick, quick) {
            (Some(q), true) => Some(q),
            (None, true) => bail!("{} has no [quick] preset", file.display()),
            _ => None,
        };
        let tasks = parse_tasks(
            q.and_then(|q| q.tasks.as_ref()).unwrap_or(&decl.tasks),
            file,
        )?;
        let methods = parse_methods(
            q.and_then(|q| q.methods.as_ref()).unwrap_or(&decl.methods),
            file,
        )?;
        let seeds = q
            .and_then(|q| q.seeds.clone())
            .unwrap_or(decl.seeds.clone());
        for (what, empty) in [
            ("tasks", tasks.is_empty()),
            ("methods", methods.is_empty()),
            ("seeds", seeds.is_empty()),
        ] {
            if empty {
                bail!("{}: {what} is empty", file.display());
            }
        }
        let mut sorted = seeds.clone();
        sorted.sort();
        sorted.dedup();
        if sorted.len() != seeds.len() {
            bail!("{}: seeds repeat a seed", file.display());
        }
        let steps = steps_map(
            "steps",
            q.and_then(|q| q.steps.as_ref()).unwrap_or(&decl.steps),
            &tasks,
            file,
        )?;
        let eval_every = steps_map(
            "eval_every",
            q.and_then(|q| q.eval_every.as_ref())
                .unwrap_or(&decl.eval_every),
            &tasks,
            file,
        )?;
        let eval_trials = q
            .and_then(|q| q.eval_trials)
            .or(decl.eval_trials)
            .unwrap_or(100);
        if eval_trials == 0 {
            bail!("{}: eval_trials must be positive", file.display());
        }
        let operator = decl.operator.clone().unwrap_or_else(|| "rule".into());
        if !OPERATORS.contains(&operator.as_str()) {
            bail!(
                "{}: operator {operator:?}: an experiment's operator is automated, one of {}",
                file.display(),
                OPERATORS.join(", ")
            );
        }
        let mut variants = Vec::new();
        for v in &decl.variant {
            if variants.iter().any(|o: &Variant| o.name == v.name) {
                bail!("{}: two variants are named {:?}", file.display(), v.name);
            }
            if v.name.is_empty()
                || !v
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
            {
                bail!(
                    "{}: variant name {:?}: use letters, digits, - and _ only",
                    file.display(),
                    v.name
                );
            }
            let mut overrides = v.agent.clone();
            if !v.ablation.is_empty() {
                if overrides.contains_key("ablation") {
                    bail!(
                        "{}: variant {}: give [ablation] either in agent or as ablation, not both",
                        file.display(),
                        v.name
                    );
                }
                overrides.insert("ablation".into(), toml::Value::Table(v.ablation.clone()));
            }
            if let Some(op) = v.operator.as_deref().filter(|o| !OPERATORS.contains(o)) {
                bail!(
                    "{}: variant {}: operator {op:?}: an experiment's operator is automated, one \
                     of {}",
                    file.display(),
                    v.name,
                    OPERATORS.join(", ")
                );
            }
            let vm = match &v.methods {
                Some(names) => Some(
                    parse_methods(names, file)
                        .with_context(|| format!("{}: variant {}", file.display(), v.name))?,
                ),
                None => None,
            };
            variants.push(Variant {
                name: v.name.clone(),
                label: v.label.clone().unwrap_or_else(|| v.name.clone()),
                methods: vm,
                overrides,
                operator: v.operator.clone(),
                operator_sim: v.operator_sim.clone(),
            });
        }
        if variants.is_empty() {
            variants.push(Variant {
                name: "default".into(),
                label: "default".into(),
                methods: None,
                overrides: toml::Table::new(),
                operator: None,
                operator_sim: Default::default(),
            });
        }
        let mut demos = std::collections::HashMap::new();
        for (t, dir) in decl.demos.iter().flatten() {
            let task: TaskId = t
                .parse()
                .map_err(|e| anyhow::anyhow!("{}: [demos] {t:?}: {e}", file.display()))?;
            let dir = std::path::absolute(file.parent().unwrap_or(Path::new(".")).join(dir))?;
            // The cells train on the standard layout and the sparse reward. A folder not
            // yet recorded is recorded by `run` before any cell starts.
            if !demos_missing(&dir) {
                crate::demos::load_for(&dir, task, "standard", "sparse")
                    .with_context(|| format!("{}: [demos] {t}", file.display()))?;
            }
            demos.insert(task, dir);
        }
        let out = out.unwrap_or_else(|| default_out(&name, quick));
        let paper_note = decl.paper.as_ref().and_then(|p| p.note.clone());
        let paper = decl
            .paper
            .as_ref()
            .map(|p| p.success.clone())
            .unwrap_or_default();
        let paper_violations = decl.paper_violations.clone().unwrap_or_default();
        let value_distribution = q
            .and_then(|q| q.value_distribution.clone())
            .or(decl.value_distribution.clone());
        if let Some(v) = &value_distribution {
            let last = tasks.iter().map(|t| steps[t.name()]).min().unwrap_or(0);
            let ascending = v.stages.windows(2).all(|w| w[0] < w[1]);
            if v.stages.is_empty()
                || !ascending
                || v.stages[0] == 0
                || v.stages[v.stages.len() - 1] > last
            {
                bail!(
                    "{}: {} stages {:?}: give ascending env steps in 1..={last} \
                     (the smallest steps of the experiment's tasks{})",
                    file.display(),
                    if quick {
                        "[quick] value_distribution"
                    } else {
                        "[value_distribution]"
                    },
                    v.stages,
                    if quick { " in the quick preset" } else { "" }
                );
            }
            if v.states == Some(0) {
                bail!(
                    "{}: [value_distribution] states must be positive",
                    file.display()
                );
            }
        }
        let spec = Spec {
            name,
            description: decl.description.clone().unwrap_or_default(),
            file: file.to_path_buf(),
            quick,
            runs_root: out.join("runs"),
            out,
            trains: true,
            disturb_trials: decl.disturb_trials,
            paper_robustness: decl
                .paper_robustness
                .as_ref()
                .map(|p| p.success.clone())
                .unwrap_or_default(),
            paper_robustness_note: decl.paper_robustness.as_ref().and_then(|p| p.note.clone()),
            tasks,
            methods,
            seeds,
            variants,
            steps,
            eval_every,
            eval_trials,
            operator,
            warmup: q.and_then(|q| q.warmup).or(decl.warmup),
            utd: decl.utd,
            demos,
            smooth: decl.smooth.unwrap_or(3).max(1),
            paper_note,
            paper,
            paper_violations,
            value_distribution,
        };
        spec.check_paper_keys(Some(&decl))?;
        spec.check_agent_settings()?;
        Ok(spec)
    }

    /// `[paper]` keys name a task, method and (optionally) variant of the full grid.
    fn check_paper_keys(&self, decl: Option<&FileDecl>) -> Result<()> {
        let (all_tasks, all_methods) = match decl {
            Some(d) => (
                parse_tasks(&d.tasks, &self.file)?,
                parse_methods(&d.methods, &self.file)?,
            ),
            None => (self.tasks.clone(), self.methods.clone()),
        };
        for (table, keys) in [
            ("paper", self.paper.keys().collect::<Vec<_>>()),
            ("paper_violations", self.paper_violations.keys().collect()),
            ("paper_robustness", self.paper_robustness.keys().collect()),
        ] {
            for k in keys {
                let parts: Vec<&str> = k.split('.').collect();
                let ok = (2..=3).contains(&parts.len())
                    && all_tasks.iter().any(|t| t.name() == parts[0])
                    && all_methods.iter().any(|m| m.as_str() == parts[1])
                    && parts
                        .get(2)
                        .is_none_or(|v| self.variants.iter().any(|x| x.name == *v));
                if !ok {
                    bail!(
                        "{}: [{table}] key {k:?} is not \"task.method\" or \
                         \"task.method.variant\" of this experiment's grid",
                        self.file.display()
                    );
                }
            }
        }
        Ok(())
    }

    fn check_agent_settings(&self) -> Result<()> {
        for v in &self.variants {
            let toml = v.agent_toml()?;
            for &t in &self.tasks {
                for &m in &self.methods {
                    let base = crate::inprocess::agent_config_for(
                        t,
                        simhost::Spread::Standard,
                        m,
                        self.seeds[0],
                    )?;
                    let cfg = base.with_overrides(&toml).with_context(|| {
                        format!(
                            "{}: variant {}: agent settings {toml:?}",
                            self.file.display(),
                            v.name
                        )
                    })?;
                    crate::validate::agent_values(&cfg).with_context(|| {
                        format!(
                            "{}: variant {} on {t} {}",
                            self.file.display(),
                            v.name,
                            m.as_str()
                        )
                    })?;
                }
            }
        }
        Ok(())
    }

    pub fn steps_for(&self, task: TaskId) -> u64 {
        self.steps[task.name()]
    }

    pub fn eval_every_for(&self, task: TaskId) -> u64 {
        self.eval_every[task.name()]
    }

    /// Whether variant `v` applies to method `m`.
    pub fn applies(&self, v: usize, m: Method) -> bool {
        self.variants[v]
            .methods
            .as_ref()
            .is_none_or(|ms| ms.contains(&m))
    }

    /// The grid, task-major (tasks, then methods, variants, seeds).
    pub fn cells(&self) -> Vec<Cell> {
        let mut v = Vec::new();
        for &task in &self.tasks {
            for &method in &self.methods {
                for variant in (0..self.variants.len()).filter(|&v| self.applies(v, method)) {
                    for &seed in &self.seeds {
                        v.push(Cell {
                            task,
                            method,
                            variant,
                            seed,
                            steps: self.steps_for(task),
                        });
                    }
                }
            }
        }
        v
    }

    pub fn cell_id(&self, c: &Cell) -> String {
        format!(
            "{}-{}-{}-s{}",
            c.task.name(),
            c.method.as_str(),
            self.variants[c.variant].name,
            c.seed
        )
    }

    pub fn cell_dir(&self, c: &Cell) -> PathBuf {
        self.runs_root.join(self.cell_id(c))
    }

    /// The robustness evaluation of a cell: `<out>/robustness/<cell>.json`.
    pub fn robustness_file(&self, c: &Cell) -> PathBuf {
        self.out
            .join("robustness")
            .join(format!("{}.json", self.cell_id(c)))
    }

    /// The operator of a cell: its variant's, else the experiment's.
    pub fn operator_of(&self, c: &Cell) -> &str {
        self.variants[c.variant]
            .operator
            .as_deref()
            .unwrap_or(&self.operator)
    }

    /// The flags of `gains train` for a cell (without --resume).
    pub fn train_args(&self, c: &Cell) -> Result<Vec<String>> {
        let mut a: Vec<String> = [
            "train",
            "--in-process",
            "--task",
            c.task.name(),
            "--method",
            c.method.as_str(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let mut kv = |k: &str, v: String| {
            a.push(k.into());
            a.push(v);
        };
        kv("--seed", c.seed.to_string());
        kv("--steps", c.steps.to_string());
        kv("--eval-every", self.eval_every_for(c.task).to_string());
        kv("--eval-trials", self.eval_trials.to_string());
        kv("--operator", self.operator_of(c).to_string());
        if let Some(w) = self.warmup {
            kv("--warmup", w.to_string());
        }
        if let Some(u) = self.utd {
            kv("--utd", u.to_string());
        }
        if let Some(d) = self.demos.get(&c.task) {
            kv("--demos", d.display().to_string());
        }
        if let Some(vd) = &self.value_distribution {
            let list: Vec<String> = vd.stages.iter().map(u64::to_string).collect();
            kv("--snapshots", list.join(","));
        }
        let v = &self.variants[c.variant];
        if !v.overrides.is_empty() {
            kv("--agent", v.agent_toml()?);
        }
        if v.operator_sim != Default::default() {
            kv("--operator-sim", toml::to_string(&v.operator_sim)?);
        }
        kv("--out", self.cell_dir(c).display().to_string());
        a.push("--json".into());
        Ok(a)
    }
}

// ---------------------------------------------------------------------------------------
// The state of a cell's run folder.

/// The `[train]` section of an in-process run's config.toml, its `[agent]` table and its
/// simulated operator's overrides (`[teleop.sim]`, default where absent).
pub struct RunConfig {
    pub train: toml::Table,
    pub agent: toml::Table,
    pub sim: shm_schema::config::SimOperatorOverrides,
}

pub fn read_run_config(dir: &Path) -> Result<RunConfig> {
    let p = dir.join("config.toml");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    let t: toml::Table =
        toml::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
    let train = t
        .get("train")
        .and_then(|v| v.as_table())
        .with_context(|| {
            format!(
                "{} has no [train] section: not an in-process run",
                p.display()
            )
        })?
        .clone();
    let agent = t
        .get("agent")
        .and_then(|v| v.as_table())
        .with_context(|| format!("{} has no [agent] section", p.display()))?
        .clone();
    let sim = match t.get("teleop").and_then(|v| v.get("sim")) {
        Some(v) => v
            .clone()
            .try_into()
            .with_context(|| format!("{}: [teleop.sim]", p.display()))?,
        None => Default::default(),
    };
    Ok(RunConfig { train, agent, sim })
}

/// Whether `have` holds every key of `want` with an equal value (floats to 1e-9).
fn holds(have: &toml::Table, want: &toml::Table, path: &str, diffs: &mut Vec<String>) {
    for (k, w) in want {
        let key = if path.is_empty() {
            k.clone()
        } else {
            format!("{path}.{k}")
        };
        match (have.get(k), w) {
            (Some(toml::Value::Table(h)), toml::Value::Table(w)) => holds(h, w, &key, diffs),
            (Some(h), w) if values_equal(h, w) => {}
            (h, w) => diffs.push(format!(
                "[agent] {key} = {} (the experiment: {w})",
                h.map_or("missing".to_string(), |h| h.to_string())
            )),
        }
    }
}

fn values_equal(a: &toml::Value, b: &toml::Value) -> bool {
    use toml::Value::{Float, Integer};
    match (a, b) {
        (Float(x), Float(y)) => (x - y).abs() <= 1e-9 * x.abs().max(1.0),
        (Float(x), Integer(y)) | (Integer(y), Float(x)) => (x - *y as f64).abs() <= 1e-9,
        _ => a == b,
    }
}

/// What in a run's config disagrees with the cell (empty: it is this cell's run).
pub fn config_differences(spec: &Spec, c: &Cell, cfg: &RunConfig) -> Vec<String> {
    let mut d = Vec::new();
    let s = |k: &str| cfg.train.get(k).and_then(|v| v.as_str()).map(String::from);
    let i = |k: &str| cfg.train.get(k).and_then(|v| v.as_integer());
    let expect_str = [
        ("task", c.task.name().to_string()),
        ("method", c.method.as_str().to_string()),
        ("mode", "in-process".to_string()),
    ];
    for (k, want) in expect_str {
        if s(k).as_deref() != Some(want.as_str()) {
            d.push(format!(
                "[train] {k} = {} (the experiment: {want:?})",
                s(k).map_or("missing".into(), |v| format!("{v:?}"))
            ));
        }
    }
    let expect_int = [
        ("seed", c.seed as i64),
        ("eval_every", spec.eval_every_for(c.task) as i64),
        ("eval_trials", i64::from(spec.eval_trials)),
    ];
    for (k, want) in expect_int {
        if i(k) != Some(want) {
            d.push(format!(
                "[train] {k} = {} (the experiment: {want})",
                i(k).map_or("missing".into(), |v| v.to_string())
            ));
        }
    }
    // A run of a smaller budget is trained on to the cell's (`--resume` with the larger
    // `--steps`); one of a larger budget is another run.
    match i("steps") {
        Some(n) if (1..=c.steps as i64).contains(&n) => {}
        n => d.push(format!(
            "[train] steps = {} (the experiment: {}; a run is trained on to a larger budget, \
             never cut to a smaller one)",
            n.map_or("missing".into(), |v| v.to_string()),
            c.steps
        )),
    }
    let want_sim = &spec.variants[c.variant].operator_sim;
    if cfg.sim != *want_sim {
        d.push(format!(
            "[teleop.sim] {:?} (the experiment: {want_sim:?})",
            cfg.sim
        ));
    }
    let op = s("operator").unwrap_or_default();
    let op_kind = if op.starts_with("rule") { "rule" } else { &op };
    if op_kind != spec.operator_of(c) {
        d.push(format!(
            "[train] operator = {op:?} (the experiment: {:?})",
            spec.operator_of(c)
        ));
    }
    if let Some(w) = spec.warmup
        && i("warmup") != Some(w as i64)
    {
        d.push(format!("[train] warmup differs (the experiment: {w})"));
    }
    if let Some(u) = spec.utd
        && i("utd") != Some(i64::from(u))
    {
        d.push(format!("[train] utd differs (the experiment: {u})"));
    }
    let want = spec.demos.get(&c.task).map(|p| p.display().to_string());
    if s("demos") != want {
        d.push(format!(
            "[train] demos = {} (the experiment: {})",
            s("demos").map_or("none".into(), |v| format!("{v:?}")),
            want.map_or("none".into(), |v| format!("{v:?}"))
        ));
    }
    holds(&cfg.agent, &spec.variants[c.variant].overrides, "", &mut d);
    d
}

/// Why a cell's run may not go on in this experiment: it was trained under the simulated
/// operators' stall rule from before the following rule (its resume point records no
/// `stall_rule`), while the cell asks for today's. Mixing the two in one table would compare
/// two benchmarks.
pub fn old_stall_rule(spec: &Spec, c: &Cell) -> Option<String> {
    let dir = spec.cell_dir(c);
    if !spec.operator_of(c).starts_with("sim-")
        || spec.variants[c.variant].operator_sim.follow_cos.is_some()
    {
        return None;
    }
    crate::inprocess::started_before_following_rule(&dir).then(|| {
        format!(
            "{} was trained under the simulated operators' stall rule from before 2026-12-22 \
             (a step following the expert counted as a stall; docs/operators.md): its figures \
             are not comparable with this experiment's other cells. Nothing was run or \
             changed; move the folder away to train it again, or give the variant \
             operator_sim = {{ follow_cos = 2.0 }} to keep the old rule",
            dir.display()
        )
    })
}

/// The env steps of the last row of a run's eval.csv (0 without one).
pub fn eval_csv_reach(dir: &Path) -> u64 {
    let Ok(text) = std::fs::read_to_string(dir.join("eval.csv")) else {
        return 0;
    };
    text.lines()
        .skip(1)
        .filter_map(|l| l.split(',').next()?.parse::<u64>().ok())
        .max()
        .unwrap_or(0)
}

pub fn final_checkpoint(dir: &Path) -> PathBuf {
    dir.join("checkpoints").join("latest.safetensors")
}

#[derive(Debug, PartialEq)]
pub enum CellState {
    /// No run folder yet.
    Missing,
    /// Stopped part-way (`reached` env steps evaluated): continues from its resume point.
    Partial {
        reached: u64,
    },
    Finished,
}

/// The state of a cell's run folder; an error when it holds another run.
pub fn cell_state(spec: &Spec, c: &Cell) -> Result<CellState> {
    let dir = spec.cell_dir(c);
    match std::fs::symlink_metadata(&dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(CellState::Missing),
        Err(e) => return Err(e).with_context(|| format!("reading {}", dir.display())),
        Ok(m) if !m.is_dir() => bail!("{} is not a folder", dir.display()),
        Ok(_) => {}
    }
    if !dir.join("config.toml").exists() {
        // Killed before the trainer wrote its config: `gains train` judges the rest.
        return Ok(CellState::Partial { reached: 0 });
    }
    let cfg = read_run_config(&dir)?;
    let diffs = config_differences(spec, c, &cfg);
    if !diffs.is_empty() {
        bail!(
            "{} holds another run than the experiment's cell {} ({}): it belongs to another \
             experiment or an earlier version of {}. Nothing was run or changed; move that \
             folder away, or give another --out",
            dir.display(),
            spec.cell_id(c),
            diffs.join("; "),
            spec.file.display()
        );
    }
    let reached = eval_csv_reach(&dir);
    Ok(if reached >= c.steps && final_checkpoint(&dir).exists() {
        CellState::Finished
    } else {
        CellState::Partial { reached }
    })
}

// ---------------------------------------------------------------------------------------
// The out folder.

fn marker_text(spec: &Spec) -> String {
    format!(
        "# A gains experiment folder (gains experiment / gains report).\nschema = \"{SCHEMA}\"\n\
         experiment = \"{}\"\nquick = {}\n",
        spec.name, spec.quick
    )
}

/// Checks that `spec.out` is this experiment's folder (or new / empty) and marks it.
pub fn check_out_folder(spec: &Spec, create: bool) -> Result<()> {
    let out = &spec.out;
    let marker = out.join(MARKER);
    match std::fs::read_to_string(&marker) {
        Ok(text) => {
            let t: toml::Table = toml::from_str(&text)
                .with_context(|| format!("{} is not an experiment marker", marker.display()))?;
            let schema = t.get("schema").and_then(|v| v.as_str()).unwrap_or("");
            if schema != SCHEMA {
                bail!(
                    "{} was written by another version of gains (schema {schema:?}, this one \
                     reads {SCHEMA:?}): choose another --out",
                    out.display()
                );
            }
            let name = t.get("experiment").and_then(|v| v.as_str()).unwrap_or("");
            let quick = t.get("quick").and_then(|v| v.as_bool()).unwrap_or(false);
            if name != spec.name || quick != spec.quick {
                bail!(
                    "{} belongs to experiment {name:?}{}, not {:?}{}: choose another --out",
                    out.display(),
                    if quick { " (--quick)" } else { "" },
                    spec.name,
                    if spec.quick { " (--quick)" } else { "" }
                );
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let empty = match std::fs::read_dir(out) {
                Ok(mut d) => d.next().is_none(),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => true,
                Err(e) => return Err(e).with_context(|| format!("reading {}", out.display())),
            };
            if !empty {
                bail!(
                    "{} is not empty and is not an experiment folder (no {MARKER}): choose \
                     another --out",
                    out.display()
                );
            }
            if !create {
                bail!(
                    "{} holds no experiment yet: run `gains experiment {}{}` first",
                    out.display(),
                    spec.file.display(),
                    if spec.quick { " --quick" } else { "" }
                );
            }
            std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
            crate::runfolder::write_nofollow(&marker, marker_text(spec))
        }
        Err(e) => Err(e).with_context(|| format!("reading {}", marker.display())),
    }
}

/// `<out>/.experiment.lock`, held (flock) while this process runs the experiment.
fn lock_out_folder(out: &Path) -> Result<std::fs::File> {
    let p = out.join(LOCK);
    let f = crate::runfolder::open_nofollow(&p, true)
        .with_context(|| format!("opening {}", p.display()))?;
    // SAFETY: flock on a descriptor this function owns.
    if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        bail!(
            "{} is in use: another `gains experiment` runs there ({} is locked); wait for it \
             or stop it",
            out.display(),
            p.display()
        );
    }
    Ok(f)
}

// ---------------------------------------------------------------------------------------
// Running the grid.

/// What a finished child reported (its `--json` line).
#[derive(Default)]
struct Finished {
    final_success: f64,
    steps_to_90: Option<u64>,
    violations: u64,
    intervention_ratio: f64,
    wall_s: f64,
}

/// `steps N ...`: the env steps of one of the trainer's progress lines (one per evaluation
/// point), and its `eval success X %`.
pub fn parse_progress(line: &str) -> Option<(u64, Option<f64>)> {
    let mut w = line.split_whitespace();
    if w.next()? != "steps" {
        return None;
    }
    let steps = w.next()?.parse().ok()?;
    let rest: Vec<&str> = line.split_whitespace().collect();
    let success = rest
        .windows(3)
        .find(|x| x[0] == "eval" && x[1] == "success")
        .and_then(|x| x[2].parse().ok());
    Some((steps, success))
}

/// Threads each of `jobs` concurrent runs gets (`RAYON_NUM_THREADS`, which the agent's
/// split update and kernels follow): the CPUs shared out, at least one.
pub fn threads_per_job(jobs: usize) -> usize {
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    (cpus / jobs.max(1)).max(1)
}

/// Gives a child its share of the CPUs unless the caller's environment says otherwise.
fn share_cpus(cmd: &mut Command, threads: usize) {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        cmd.env("RAYON_NUM_THREADS", threads.to_string());
    }
}

fn run_cell(
    spec: &Spec,
    c: &Cell,
    restart: bool,
    threads: usize,
    bar: &ProgressBar,
    overall: &ProgressBar,
) -> Result<Finished> {
    let id = spec.cell_id(c);
    let logs = spec.out.join("logs");
    std::fs::create_dir_all(&logs)?;
    let log_path = logs.join(format!("{id}.log"));
    let mut log = crate::runfolder::open_nofollow(&log_path, false)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let exe = std::env::current_exe().context("locating the gains binary")?;
    let mut args = spec.train_args(c)?;
    if restart {
        args.push("--resume".into());
    }
    writeln!(log, "# {} {}", exe.display(), args.join(" "))?;
    let mut cmd = Command::new(&exe);
    share_cpus(&mut cmd, threads);
    cmd.args(&args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::from(log.try_clone()?));
    {
        use std::os::unix::process::CommandExt;
        // SAFETY: prctl is async-signal-safe; the child dies with the thread that started it
        // (this runner), so a killed experiment leaves no orphaned training behind.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
    }
    let mut child = cmd
        .spawn()
        .with_context(|| format!("starting {}", exe.display()))?;
    let stdout = child.stdout.take().expect("piped");
    let mut last_steps = 0u64;
    let mut json = None;
    for line in std::io::BufReader::new(stdout).lines() {
        let line = line?;
        writeln!(log, "{line}")?;
        if let Some((steps, success)) = parse_progress(&line) {
            let steps = steps.min(c.steps);
            overall.inc(steps.saturating_sub(last_steps));
            last_steps = last_steps.max(steps);
            bar.set_position(steps);
            if let Some(s) = success {
                bar.set_message(format!("eval success {s:5.1} %"));
            }
        } else if line.starts_with('{') {
            json = Some(line);
        }
    }
    let status = child.wait()?;
    overall.inc(c.steps.saturating_sub(last_steps));
    if !status.success() {
        let text = std::fs::read_to_string(&log_path).unwrap_or_default();
        let tail: Vec<&str> = text.lines().rev().take(6).collect();
        let tail: Vec<&str> = tail.into_iter().rev().collect();
        bail!(
            "{id}: gains train ended with {status}; last lines of {}:\n  {}",
            log_path.display(),
            tail.join("\n  ")
        );
    }
    let v: serde_json::Value = serde_json::from_str(json.as_deref().unwrap_or("{}"))
        .with_context(|| format!("{id}: the trainer's JSON summary"))?;
    Ok(Finished {
        final_success: v["final_success_rate"].as_f64().unwrap_or(f64::NAN),
        steps_to_90: v["steps_to_90"].as_u64(),
        violations: v["violations"].as_u64().unwrap_or(0),
        intervention_ratio: v["intervention_ratio"].as_f64().unwrap_or(f64::NAN),
        wall_s: v["wall_s"].as_f64().unwrap_or(f64::NAN),
    })
}

/// Demonstrations a missing `[demos]` folder is recorded with: the paper's IBRL count.
const DEMO_EPISODES: u32 = 20;

/// Whether a `[demos]` folder is still to be recorded (absent, or empty).
fn demos_missing(dir: &Path) -> bool {
    std::fs::read_dir(dir).map_or(true, |mut e| e.next().is_none())
}

pub fn run(a: ExperimentArgs) -> Result<()> {
    crate::validate::at_least_one("--jobs", a.jobs as u64)?;
    let spec = Spec::load_with(&a.file, a.quick, a.out.clone(), a.runs.clone())?;
    let cells = spec.cells();
    // The folder is this experiment's (or new), and ours while we run.
    let lock = if a.dry_run {
        if spec.out.join(MARKER).exists() {
            check_out_folder(&spec, false)?;
        }
        None
    } else {
        check_out_folder(&spec, true)?;
        Some(lock_out_folder(&spec.out)?)
    };
    // Every cell is judged before anything runs: a folder of another run stops it here.
    let mut states = Vec::new();
    let mut refused = Vec::new();
    for c in &cells {
        if let Some(why) = old_stall_rule(&spec, c) {
            refused.push(why);
        }
        match cell_state(&spec, c) {
            Ok(s) => states.push(s),
            Err(e) => {
                refused.push(format!("{e:#}"));
                states.push(CellState::Missing);
            }
        }
    }
    if !refused.is_empty() {
        bail!("{}", refused.join("\n"));
    }
    let todo: Vec<(Cell, bool)> = cells
        .iter()
        .zip(&states)
        .filter(|_| spec.trains)
        .filter_map(|(c, s)| match s {
            CellState::Finished => None,
            CellState::Missing => Some((c.clone(), false)),
            CellState::Partial { .. } => Some((c.clone(), true)),
        })
        .collect();
    let finished = states.iter().filter(|s| **s == CellState::Finished).count();
    println!(
        "experiment {}{}: {} runs ({} tasks, {} methods, {} variants, {} seeds), {} finished \
         (skipped), {} to run, {} at once; out {}",
        spec.name,
        if spec.quick { " (quick)" } else { "" },
        cells.len(),
        spec.tasks.len(),
        spec.methods.len(),
        spec.variants.len(),
        spec.seeds.len(),
        finished,
        todo.len(),
        a.jobs.min(todo.len().max(1)),
        spec.out.display()
    );
    for (c, s) in cells.iter().zip(&states) {
        match s {
            CellState::Finished if spec.trains => {
                println!("skipped {}: finished", spec.cell_id(c))
            }
            CellState::Finished => {}
            _ if !spec.trains => println!(
                "waiting {}: no finished run in {} (run `gains experiment` on the runs_from file)",
                spec.cell_id(c),
                spec.cell_dir(c).display()
            ),
            CellState::Partial { reached } => println!(
                "resume {}: {} at {reached} of {} steps (continues from its last resume point in {})",
                spec.cell_id(c),
                if final_checkpoint(&spec.cell_dir(c)).exists() {
                    "finished a smaller budget"
                } else {
                    "stopped"
                },
                c.steps,
                spec.cell_dir(c).display()
            ),
            CellState::Missing => {}
        }
    }
    let mut to_record: Vec<(TaskId, &PathBuf)> = spec
        .demos
        .iter()
        .filter(|(t, d)| demos_missing(d) && todo.iter().any(|(c, _)| c.task == **t))
        .map(|(t, d)| (*t, d))
        .collect();
    to_record.sort_by_key(|(t, _)| t.to_string());
    if a.dry_run {
        for (t, d) in &to_record {
            println!(
                "would record: {DEMO_EPISODES} demonstrations of {t} into {}",
                d.display()
            );
        }
        for (c, _) in &todo {
            println!(
                "would run: {} {}",
                std::env::current_exe()?.display(),
                spec.train_args(c)?.join(" ")
            );
        }
        return Ok(());
    }
    for (task, dir) in to_record {
        let m = crate::demos::record(&crate::demos::DemoOptions {
            task,
            episodes: DEMO_EPISODES,
            seed: 0,
            spread: simhost::Spread::Standard,
            reward: simhost::RewardMode::Sparse,
            out: dir.clone(),
        })
        .with_context(|| format!("recording the [demos] of {task} into {}", dir.display()))?;
        println!(
            "recorded {task} demonstrations: {} of {} expert episodes kept, {} transitions, in {}",
            m.kept_episodes,
            m.episodes,
            m.transitions,
            dir.display()
        );
    }
    std::fs::copy(&spec.file, spec.out.join("experiment.toml")).with_context(|| {
        format!(
            "copying {} into {}",
            spec.file.display(),
            spec.out.display()
        )
    })?;
    let mut failures = run_grid(&spec, &todo, a.jobs)?;
    if let Some(trials) = spec.disturb_trials {
        failures.extend(run_robustness(&spec, trials, a.jobs)?);
    }
    let summary = crate::report::write(&spec)?;
    println!("{summary}");
    if !failures.is_empty() {
        bail!(
            "{} of {} runs failed (the report covers the finished ones):\n{}",
            failures.len(),
            todo.len(),
            failures.join("\n")
        );
    }
    drop(lock);
    Ok(())
}

/// `gains eval --disturb` of every finished cell's final checkpoint that has no
/// `<out>/robustness/<cell>.json` yet, `jobs` at once.
fn run_robustness(spec: &Spec, trials: u32, jobs: usize) -> Result<Vec<String>> {
    let mut todo = Vec::new();
    for c in spec.cells() {
        if cell_state(spec, &c)? == CellState::Finished {
            if spec.robustness_file(&c).exists() {
                println!("skipped robustness {}: evaluated", spec.cell_id(&c));
            } else {
                todo.push(c);
            }
        }
    }
    if todo.is_empty() {
        return Ok(vec![]);
    }
    std::fs::create_dir_all(spec.out.join("robustness"))?;
    let exe = std::env::current_exe().context("locating the gains binary")?;
    let bar = ProgressBar::new(todo.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>28} [{elapsed_precise}] {wide_bar} {pos}/{len} runs, ETA {eta_precise}",
        )?
        .progress_chars("=> "),
    );
    bar.set_prefix("robustness");
    bar.enable_steady_tick(Duration::from_millis(500));
    let queue = Mutex::new(todo.into_iter().collect::<VecDeque<_>>());
    let failures = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..jobs {
            s.spawn(|| {
                while let Some(c) = queue.lock().unwrap().pop_front() {
                    let id = spec.cell_id(&c);
                    let seed = c.seed.wrapping_add(DISTURB_SEED_OFFSET);
                    let r = (|| -> Result<String> {
                        let dir = spec.cell_dir(&c);
                        let mut cmd = Command::new(&exe);
                        share_cpus(&mut cmd, threads_per_job(jobs));
                        let out = cmd
                            .arg("eval")
                            .arg("--run")
                            .arg(&dir)
                            .args(["--disturb", "--json", "--trials"])
                            .arg(trials.to_string())
                            .arg("--seed")
                            .arg(seed.to_string())
                            .stdin(Stdio::null())
                            .output()?;
                        if !out.status.success() {
                            bail!(
                                "gains eval --disturb ended with {}: {}",
                                out.status,
                                String::from_utf8_lossy(&out.stderr).trim()
                            );
                        }
                        let text = String::from_utf8_lossy(&out.stdout);
                        let report: serde_json::Value = serde_json::from_str(
                            text.lines().last().context("gains eval printed nothing")?,
                        )?;
                        let v = serde_json::json!({
                            "cell": id,
                            "seed": c.seed,
                            "eval_seed": seed,
                            "trials": trials,
                            "disturb": true,
                            "report": report,
                        });
                        let path = spec.robustness_file(&c);
                        let tmp = path.with_extension("json.tmp");
                        crate::runfolder::write_nofollow(&tmp, serde_json::to_string_pretty(&v)?)?;
                        std::fs::rename(&tmp, &path)?;
                        Ok(format!(
                            "robustness {id}: success under disturbance {:.1} % ({trials} trials)",
                            100.0 * report["success_rate"].as_f64().unwrap_or(f64::NAN)
                        ))
                    })();
                    let line = r.unwrap_or_else(|e| {
                        let m = format!("failed robustness {id}: {e:#}");
                        failures.lock().unwrap().push(m.clone());
                        m
                    });
                    bar.suspend(|| println!("{line}"));
                    bar.inc(1);
                }
            });
        }
    });
    bar.finish_and_clear();
    Ok(failures.into_inner().unwrap())
}

fn run_grid(spec: &Spec, todo: &[(Cell, bool)], jobs: usize) -> Result<Vec<String>> {
    if todo.is_empty() {
        return Ok(vec![]);
    }
    let multi = MultiProgress::new();
    let total: u64 = todo.iter().map(|(c, _)| c.steps).sum();
    let overall = multi.add(ProgressBar::new(total));
    overall.set_style(
        ProgressStyle::with_template(
            "{prefix:>28} [{elapsed_precise}] {wide_bar} {pos}/{len} steps, ETA {eta_precise} {msg}",
        )?
        .progress_chars("=> "),
    );
    overall.set_prefix(format!("{} overall", spec.name));
    overall.set_message(format!("0/{} runs", todo.len()));
    overall.enable_steady_tick(Duration::from_millis(500));
    let job_style = ProgressStyle::with_template(
        "{prefix:>28} [{elapsed_precise}] {bar:30} {pos:>6}/{len:6} steps {msg}",
    )?
    .progress_chars("=> ");
    let queue = Mutex::new(todo.iter().cloned().collect::<VecDeque<_>>());
    let failures = Mutex::new(Vec::new());
    let done = std::sync::atomic::AtomicUsize::new(0);
    let start = Instant::now();
    let threads = threads_per_job(jobs.min(todo.len()));
    std::thread::scope(|s| {
        for _ in 0..jobs.min(todo.len()) {
            s.spawn(|| {
                loop {
                    let Some((c, restart)) = queue.lock().unwrap().pop_front() else {
                        break;
                    };
                    let id = spec.cell_id(&c);
                    let bar = multi.insert_before(&overall, ProgressBar::new(c.steps));
                    bar.set_style(job_style.clone());
                    bar.set_prefix(id.clone());
                    let r = run_cell(spec, &c, restart, threads, &bar, &overall);
                    bar.finish_and_clear();
                    multi.remove(&bar);
                    let n = done.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
                    overall.set_message(format!("{n}/{} runs", todo.len()));
                    let line = match r {
                        Ok(f) => format!(
                            "done {id}: final success {:.1} %, 90 % {}, {} training violations, \
                             intervention ratio {:.3}, {:.0} s",
                            100.0 * f.final_success,
                            f.steps_to_90
                                .map_or("never reached".into(), |s| format!("at {s} steps")),
                            f.violations,
                            f.intervention_ratio,
                            f.wall_s
                        ),
                        Err(e) => {
                            let msg = format!("failed {id}: {e:#}");
                            failures.lock().unwrap().push(msg.clone());
                            msg
                        }
                    };
                    // Above the bars on a terminal; plain lines otherwise.
                    multi.suspend(|| {
                        println!("{line}");
                        let _ = std::io::stdout().flush();
                    });
                }
            });
        }
    });
    overall.finish_and_clear();
    println!(
        "ran {} runs in {:.0} s",
        todo.len(),
        start.elapsed().as_secs_f64()
    );
    Ok(failures.into_inner().unwrap())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, text: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("gains-exp-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join(format!("{name}.toml"));
        std::fs::write(&p, text).unwrap();
        p
    }

    const SMALL: &str = "tasks = [\"pick-cube\"]\nmethods = [\"gains\", \"hil-serl\"]\n\
        seeds = [0, 1]\nsteps = 600\neval_every = 200\n\
        [[variant]]\nname = \"paper\"\nagent = { polyak_tau = 0.005, policy_average = 0.0 }\n\
        [[variant]]\nname = \"nopess\"\nablation = { pessimistic_exploration = false }\n\
        [quick]\nsteps = 300\neval_trials = 10\n[paper]\n\"pick-cube.gains\" = 90\n";

    #[test]
    fn experiment_files_resolve_to_a_grid_with_the_quick_preset_apart() {
        let f = write("grid", SMALL);
        let s = Spec::load(&f, false, None).unwrap();
        assert_eq!(s.cells().len(), 2 * 2 * 2);
        assert_eq!(s.eval_trials, 100, "the paper's 100 trials by default");
        assert_eq!(s.out, PathBuf::from("runs/experiments/grid"));
        let q = Spec::load(&f, true, None).unwrap();
        assert_eq!((q.eval_trials, q.steps_for(TaskId::PickCube)), (10, 300));
        assert_eq!(q.out, PathBuf::from("runs/experiments/grid-quick"));
        let c = &s.cells()[2];
        assert_eq!(s.cell_id(c), "pick-cube-gains-nopess-s0");
        let args = s.train_args(c).unwrap();
        let agent = &args[args.iter().position(|a| a == "--agent").unwrap() + 1];
        assert!(agent.contains("[ablation]") && agent.contains("pessimistic_exploration = false"));
    }

    #[test]
    fn an_experiments_demos_reach_its_cells_of_that_task() {
        let f = write("demos", &format!("{SMALL}[demos]\n\"pick-cube\" = \"d\"\n"));
        let d = f.parent().unwrap().join("d");
        let _ = std::fs::remove_dir_all(&d);
        crate::demos::record(&crate::demos::DemoOptions {
            task: TaskId::PickCube,
            episodes: 1,
            seed: 0,
            spread: simhost::Spread::Standard,
            reward: simhost::RewardMode::Sparse,
            out: d.clone(),
        })
        .unwrap();
        let s = Spec::load(&f, false, None).unwrap();
        let args = s.train_args(&s.cells()[0]).unwrap();
        let at = args.iter().position(|a| a == "--demos").unwrap();
        assert_eq!(
            PathBuf::from(&args[at + 1]),
            std::path::absolute(&d).unwrap()
        );
        // A run without them is not this cell's.
        let cfg = RunConfig {
            train: toml::Table::new(),
            agent: toml::Table::new(),
            sim: Default::default(),
        };
        let diff = config_differences(&s, &s.cells()[0], &cfg);
        assert!(
            diff.iter().any(|x| x.starts_with("[train] demos = none")),
            "{diff:?}"
        );
        // Another task's demonstrations are refused when the file is read.
        let g = write(
            "demos-bad",
            &format!(
                "{SMALL}[demos]\n\"open-cabinet\" = \"../gains-exp-demos-{}/d\"\n",
                std::process::id()
            ),
        );
        let err = format!("{:#}", Spec::load(&g, false, None).unwrap_err());
        assert!(
            err.contains("[demos] open-cabinet") && err.contains("another run"),
            "{err}"
        );
        let _ = std::fs::remove_dir_all(f.parent().unwrap());
        let _ = std::fs::remove_dir_all(g.parent().unwrap());
    }

    #[test]
    fn a_demos_folder_not_yet_recorded_is_accepted_and_a_stray_one_refused() {
        let f = write(
            "demos-new",
            &format!("{SMALL}[demos]\n\"pick-cube\" = \"d\"\n"),
        );
        let d = f.parent().unwrap().join("d");
        let _ = std::fs::remove_dir_all(&d);
        let s = Spec::load(&f, false, None).unwrap();
        assert!(demos_missing(&s.demos[&TaskId::PickCube]));
        std::fs::create_dir_all(&d).unwrap();
        assert!(demos_missing(&d), "an empty folder is still to be recorded");
        std::fs::write(d.join("notes.txt"), "mine").unwrap();
        assert!(!demos_missing(&d));
        let err = format!("{:#}", Spec::load(&f, false, None).unwrap_err());
        assert!(err.contains("[demos] pick-cube"), "{err}");
        let _ = std::fs::remove_dir_all(f.parent().unwrap());
    }

    #[test]
    fn bad_experiment_files_are_refused_naming_the_problem() {
        let bad = [
            (SMALL.replace("hil-serl", "hil-sarl"), "hil-sarl"),
            (SMALL.replace("pick-cube\"]", "pick-cub\"]"), "pick-cub"),
            (SMALL.replace("polyak_tau", "polyak_rate"), "variant paper"),
            (SMALL.replace("eval_every", "eval_evry"), "eval_evry"),
            (
                SMALL.replace("\"pick-cube.gains\"", "\"pick-cube.rlif\""),
                "pick-cube.rlif",
            ),
            (SMALL.replace("seeds = [0, 1]", "seeds = [0, 0]"), "repeat"),
            (
                format!("{SMALL}[value_distribution]\nstages = [200, 9000]\n"),
                "[value_distribution] stages [200, 9000]",
            ),
            (
                format!("{SMALL}[value_distribution]\nstages = [400, 200]\n"),
                "ascending",
            ),
        ];
        for (i, (text, needle)) in bad.iter().enumerate() {
            let f = write(&format!("bad{i}"), text);
            let e = format!("{:#}", Spec::load(&f, false, None).unwrap_err());
            assert!(e.contains(needle), "{needle}: {e}");
        }
    }

    #[test]
    fn a_variants_operator_overrides_reach_its_cells() {
        let f = write(
            "opsim",
            &SMALL.replace(
                "name = \"nopess\"\n",
                "name = \"nopess\"\noperator_sim = { stall_steps = 15, recover_gain = 0.05 }\n",
            ),
        );
        let s = Spec::load(&f, false, None).unwrap();
        let cells = s.cells();
        let args_of = |v: &str| {
            let c = cells
                .iter()
                .find(|c| s.variants[c.variant].name == v)
                .unwrap();
            s.train_args(c).unwrap()
        };
        assert!(!args_of("paper").iter().any(|a| a == "--operator-sim"));
        let a = args_of("nopess");
        let at = a.iter().position(|x| x == "--operator-sim").unwrap();
        let o: shm_schema::config::SimOperatorOverrides = toml::from_str(&a[at + 1]).unwrap();
        assert_eq!((o.stall_steps, o.recover_gain), (Some(15), Some(0.05)));
        // As the trainer writes them back ([teleop.sim] in config.toml), they compare equal.
        let back: shm_schema::config::SimOperatorOverrides =
            toml::from_str(&toml::to_string(&o).unwrap()).unwrap();
        assert_eq!(back, o);
    }

    #[test]
    fn a_run_from_before_the_following_rule_is_refused_for_a_sim_operator_cell() {
        let f = write(
            "oldrule",
            &format!(
                "operator = \"sim-inconsistent\"\n{}",
                SMALL.replace(
                    "name = \"nopess\"\n",
                    "name = \"nopess\"\noperator_sim = { follow_cos = 2.0 }\n",
                )
            ),
        );
        let out = f.parent().unwrap().join("out");
        let s = Spec::load(&f, false, Some(out)).unwrap();
        let cells = s.cells();
        let cell = |v: &str| {
            cells
                .iter()
                .find(|c| s.variants[c.variant].name == v && c.seed == 0)
                .unwrap()
        };
        let point = |c: &Cell, text: &str| {
            let d = s.cell_dir(c);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("resume.json"), text).unwrap();
        };
        let paper = cell("paper");
        assert!(old_stall_rule(&s, paper).is_none(), "no run yet");
        point(paper, "{\"schema\": \"gains-inprocess-resume-1\"}");
        let why = old_stall_rule(&s, paper).expect("an old-rule run is refused");
        assert!(why.contains("follow_cos = 2.0"), "{why}");
        point(
            paper,
            "{\"schema\": \"gains-inprocess-resume-1\", \"stall_rule\": 2}",
        );
        assert!(old_stall_rule(&s, paper).is_none());
        // A variant that keeps the old rule on purpose takes old runs.
        let nopess = cell("nopess");
        point(nopess, "{\"schema\": \"gains-inprocess-resume-1\"}");
        assert!(old_stall_rule(&s, nopess).is_none());
    }

    #[test]
    fn progress_lines_of_the_trainer_parse() {
        let l = "steps    200  updates    400  train return    0.00 succ   0 %  eval success  45.0 %  violations   0.0 %  len  50.0      3 s  (critic 0.1)";
        assert_eq!(parse_progress(l), Some((200, Some(45.0))));
        assert_eq!(
            parse_progress("pick-cube gains seed 0: 600 env steps"),
            None
        );
    }

    #[test]
    fn a_run_folder_of_another_configuration_is_named_not_touched() {
        let f = write("cfg", SMALL);
        let s = Spec::load(&f, false, None).unwrap();
        let c = &s.cells()[0];
        let cfg = RunConfig {
            train: toml::from_str(
                "task = \"pick-cube\"\nmethod = \"gains\"\nmode = \"in-process\"\nseed = 0\n\
                 steps = 600\neval_every = 200\neval_trials = 100\noperator = \"rule(patience 5, hold 10)\"\n",
            )
            .unwrap(),
            agent: toml::from_str("polyak_tau = 0.005\npolicy_average = 0.0\n").unwrap(),
            sim: Default::default(),
        };
        assert!(config_differences(&s, c, &cfg).is_empty());
        let other = RunConfig {
            train: cfg.train.clone(),
            agent: toml::from_str("polyak_tau = 0.01\npolicy_average = 0.0\n").unwrap(),
            sim: Default::default(),
        };
        let d = config_differences(&s, c, &other);
        assert_eq!(d.len(), 1, "{d:?}");
        assert!(d[0].contains("polyak_tau"), "{d:?}");
        // A smaller budget is trained on (a resume), a larger one is another run.
        let with_steps = |n: i64| {
            let mut train = cfg.train.clone();
            train.insert("steps".into(), n.into());
            RunConfig {
                train,
                agent: cfg.agent.clone(),
                sim: Default::default(),
            }
        };
        assert!(config_differences(&s, c, &with_steps(400)).is_empty());
        let d = config_differences(&s, c, &with_steps(800));
        assert!(
            d.len() == 1 && d[0].contains("[train] steps = 800"),
            "{d:?}"
        );
        // Another simulated operator's overrides: another run.
        let patient = RunConfig {
            train: cfg.train.clone(),
            agent: cfg.agent.clone(),
            sim: toml::from_str("stall_steps = 15").unwrap(),
        };
        let d = config_differences(&s, c, &patient);
        assert!(d.len() == 1 && d[0].contains("[teleop.sim]"), "{d:?}");
    }
}
