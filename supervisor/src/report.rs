//! `gains report FILE`: an experiment's tables, curves and plots, from its run folders alone.
//!
//! Writes into the experiment's out folder:
//!
//! - `results.md`: per task, final success (mean ± std over seeds), the paper's figure beside
//!   it where the file gives one (`[paper]`), steps to first reach 90 %, total training safety
//!   violations, the training intervention ratio and the evaluation episode length.
//! - `curves/<task>.csv`: per method, variant, evaluation point and metric the mean and std
//!   over seeds, raw and smoothed.
//! - `plots/*.png|svg`: success, violation, episode-length and intervention curves (mean,
//!   shaded ±std, smoothed with a trailing window of `smooth` evaluation points: the paper
//!   smooths "with a sliding window" without giving its width), final-success and
//!   total-violation bars (the robustness/ablation figure's form).
//!
//! Protocol checks, errors rather than notes: every run evaluated with the experiment's
//! trials, and no evaluation episode seed equal to any training episode seed of the
//! experiment (the episodes' seeds are recomputed from the runs' configs, see
//! [`check_seeds_disjoint`]).

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use plotters::style::RGBColor;

use crate::experiment::{Cell, CellState, Spec};
use crate::plot;

#[derive(clap::Args)]
pub struct ReportArgs {
    /// The experiment file (experiments/<name>.toml).
    pub file: PathBuf,
    /// The `[quick]` preset's results.
    #[arg(long)]
    pub quick: bool,
    /// The experiment's out folder (default as `gains experiment`).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(a: ReportArgs) -> Result<()> {
    let spec = Spec::load(&a.file, a.quick, a.out)?;
    crate::experiment::check_out_folder(&spec, false)?;
    println!("{}", write(&spec)?);
    Ok(())
}

/// The in-process trainer evaluates on the env seed `run seed + 1_000_003`
/// (`inprocess::train`: `opt.seed.wrapping_add(1_000_003)`); a run whose `[train]` records
/// `eval_seed` is taken at its word instead.
pub const INPROCESS_EVAL_SEED_OFFSET: u64 = 1_000_003;

/// One finished run, as its folder holds it.
pub struct Run {
    pub cell: Cell,
    /// Per evaluation point, by column name of eval.csv and metrics.csv.
    pub eval: Vec<HashMap<String, f64>>,
    pub metrics: Vec<HashMap<String, f64>>,
    pub seed: u64,
    pub eval_seed: u64,
    pub eval_trials: u32,
    /// The final checkpoint under disturbance (`<out>/robustness/<cell>.json`).
    pub robustness: Option<Robustness>,
}

pub struct Robustness {
    pub success: f64,
    pub eval_seed: u64,
    pub trials: u32,
}

fn read_robustness(spec: &Spec, c: &Cell) -> Result<Option<Robustness>> {
    let p = spec.robustness_file(c);
    let text = match std::fs::read_to_string(&p) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", p.display())),
    };
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))?;
    let get = |k: &str| {
        v[k].as_u64()
            .with_context(|| format!("{}: no {k}", p.display()))
    };
    let trials = get("trials")? as u32;
    if Some(trials) != spec.disturb_trials || get("seed")? != c.seed {
        bail!(
            "{} was made with other settings ({trials} trials, seed {}) than the experiment's \
             ({:?} trials, seed {}): move it away to evaluate again",
            p.display(),
            v["seed"],
            spec.disturb_trials,
            c.seed
        );
    }
    Ok(Some(Robustness {
        success: 100.0
            * v["report"]["success_rate"]
                .as_f64()
                .with_context(|| format!("{}: no report.success_rate", p.display()))?,
        eval_seed: get("eval_seed")?,
        trials,
    }))
}

fn read_csv(p: &Path) -> Result<Vec<HashMap<String, f64>>> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .with_context(|| format!("{} is empty", p.display()))?
        .split(',')
        .collect();
    let mut rows = Vec::new();
    for (i, l) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let vals: Vec<&str> = l.split(',').collect();
        if vals.len() != header.len() {
            bail!(
                "{} line {}: {} fields, the header has {}",
                p.display(),
                i + 2,
                vals.len(),
                header.len()
            );
        }
        let mut row = HashMap::new();
        for (h, v) in header.iter().zip(vals) {
            if let Ok(x) = v.trim().parse::<f64>() {
                row.insert(h.to_string(), x);
            }
        }
        rows.push(row);
    }
    Ok(rows)
}

fn load_run(spec: &Spec, c: &Cell) -> Result<Run> {
    let dir = spec.cell_dir(c);
    let cfg = crate::experiment::read_run_config(&dir)?;
    let int = |k: &str| cfg.train.get(k).and_then(|v| v.as_integer());
    let seed = int("seed").context("config.toml: [train] seed")? as u64;
    let eval_trials = int("eval_trials").context("config.toml: [train] eval_trials")? as u32;
    let eval_seed = int("eval_seed")
        .map(|s| s as u64)
        .unwrap_or(seed.wrapping_add(INPROCESS_EVAL_SEED_OFFSET));
    let eval = read_csv(&dir.join("eval.csv"))?;
    let metrics = read_csv(&dir.join("metrics.csv"))?;
    for (name, rows, col) in [
        ("eval.csv", &eval, "success_rate"),
        ("metrics.csv", &metrics, "train_episodes"),
    ] {
        if rows.is_empty() || !rows[0].contains_key(col) || !rows[0].contains_key("env_steps") {
            bail!(
                "{}: no env_steps / {col} column: a run folder of another schema",
                dir.join(name).display()
            );
        }
    }
    Ok(Run {
        cell: c.clone(),
        robustness: read_robustness(spec, c)?,
        eval,
        metrics,
        seed,
        eval_seed,
        eval_trials,
    })
}

impl Run {
    /// Training episodes finished (and the one under way at the end).
    fn train_episodes(&self) -> u64 {
        let done: f64 = self.metrics.iter().map(|r| r["train_episodes"]).sum();
        done as u64 + 1
    }

    fn series(&self, rows: &[HashMap<String, f64>], col: &str, scale: f64) -> Vec<(u64, f64)> {
        rows.iter()
            .filter_map(|r| Some((*r.get("env_steps")? as u64, r.get(col)? * scale)))
            .collect()
    }

    pub fn final_success(&self) -> f64 {
        self.eval
            .last()
            .map_or(f64::NAN, |r| 100.0 * r["success_rate"])
    }

    pub fn steps_to_90(&self) -> Option<u64> {
        self.eval
            .iter()
            .find(|r| r["success_rate"] >= 0.9 - 1e-9)
            .map(|r| r["env_steps"] as u64)
    }

    /// Episodes that ended in a safety violation during training.
    pub fn total_violations(&self) -> f64 {
        self.metrics
            .iter()
            .map(|r| {
                (r["train_episodes"] * r.get("train_violation_rate").copied().unwrap_or(0.0))
                    .round()
            })
            .sum()
    }

    /// Expert-controlled share of all training steps (the windows' ratios weighted by their
    /// steps).
    pub fn intervention_ratio(&self) -> f64 {
        let (mut prev, mut num, mut den) = (0.0, 0.0, 0.0);
        for r in &self.metrics {
            let steps = r["env_steps"];
            let w = steps - prev;
            prev = steps;
            num += w * r.get("intervention_ratio").copied().unwrap_or(0.0);
            den += w;
        }
        if den > 0.0 { num / den } else { f64::NAN }
    }

    /// Seconds the run took, evaluations included (eval.csv's last `wall_s`).
    pub fn wall_s(&self) -> f64 {
        self.eval
            .last()
            .and_then(|r| r.get("wall_s").copied())
            .unwrap_or(f64::NAN)
    }

    pub fn final_episode_len(&self) -> f64 {
        self.eval
            .last()
            .and_then(|r| r.get("mean_episode_len").copied())
            .unwrap_or(f64::NAN)
    }
}

/// The seeds of one run that the disjointness check needs.
pub struct RunSeeds<'a> {
    pub id: &'a str,
    pub seed: u64,
    pub train_episodes: u64,
    /// Each evaluation's env seed and trials (the trainer's, the robustness evaluation's).
    pub evals: Vec<(u64, u32)>,
}

/// Fails unless every evaluation episode of every run has a seed that no training episode of
/// any run of the experiment had (episode seeds as `simhost::env::episode_seed` derives
/// them from the env seed and the episode index), and no run's evaluation env seed is
/// another's training env seed.
pub fn check_seeds_disjoint(runs: &[RunSeeds]) -> Result<()> {
    let train_env: HashMap<u64, &str> = runs.iter().map(|r| (r.seed, r.id)).collect();
    for r in runs {
        for (eval_seed, _) in &r.evals {
            if let Some(other) = train_env.get(eval_seed) {
                bail!(
                    "evaluation seeds are not disjoint from training seeds: {} evaluates on \
                     env seed {eval_seed}, the training seed of {other}; choose seeds further \
                     apart",
                    r.id
                );
            }
        }
    }
    let mut train: HashMap<u64, (&str, u64)> = HashMap::new();
    for r in runs {
        for i in 0..r.train_episodes {
            train.insert(simhost::env::episode_seed(r.seed, i), (r.id, i));
        }
    }
    for r in runs {
        for (j, s) in r.evals.iter().flat_map(|&(seed, trials)| {
            (0..u64::from(trials)).map(move |j| (j, simhost::env::episode_seed(seed, j)))
        }) {
            if let Some((other, i)) = train.get(&s) {
                bail!(
                    "evaluation seeds are not disjoint from training seeds: evaluation episode \
                     {j} of {} has episode seed {s:#x}, as training episode {i} of {other}",
                    r.id
                );
            }
        }
    }
    Ok(())
}

fn median(v: &[f64]) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| !x.is_nan()).collect();
    s.sort_by(f64::total_cmp);
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => (s[n / 2 - 1] + s[n / 2]) / 2.0,
    }
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

/// Trailing mean over `w` points (fewer at the start).
pub fn smooth(v: &[(u64, f64)], w: usize) -> Vec<(u64, f64)> {
    (0..v.len())
        .map(|i| {
            let lo = (i + 1).saturating_sub(w);
            let s = &v[lo..=i];
            (v[i].0, s.iter().map(|p| p.1).sum::<f64>() / s.len() as f64)
        })
        .collect()
}

/// Mean and std over runs at each env step all of them evaluated.
fn across(curves: &[Vec<(u64, f64)>]) -> Vec<(u64, f64, f64)> {
    let mut at: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for c in curves {
        for &(x, y) in c {
            at.entry(x).or_default().push(y);
        }
    }
    at.into_iter()
        .filter(|(_, v)| v.len() == curves.len())
        .map(|(x, v)| {
            let (m, s) = mean_std(&v);
            (x, m, s)
        })
        .collect()
}

/// A curve drawn and written for every run of an experiment.
struct Metric {
    /// File name of its plot and its `metric` in the curve CSVs.
    name: &'static str,
    title: &'static str,
    y_label: &'static str,
    /// Read from eval.csv (else from metrics.csv, the training windows).
    from_eval: bool,
    column: &'static str,
    scale: f64,
    y_max: Option<f64>,
}

const METRICS: &[Metric] = &[
    Metric {
        name: "success",
        title: "Success rate (deterministic policy, no intervention)",
        y_label: "success (%)",
        from_eval: true,
        column: "success_rate",
        scale: 100.0,
        y_max: Some(100.0),
    },
    Metric {
        name: "violations",
        title: "Safety violation rate of training episodes",
        y_label: "episodes ending in a violation (%)",
        from_eval: false,
        column: "train_violation_rate",
        scale: 100.0,
        y_max: None,
    },
    Metric {
        name: "eval_violations",
        title: "Safety violation rate of evaluation episodes",
        y_label: "episodes ending in a violation (%)",
        from_eval: true,
        column: "violation_rate",
        scale: 100.0,
        y_max: None,
    },
    Metric {
        name: "episode_length",
        title: "Episode length (evaluation episodes)",
        y_label: "steps",
        from_eval: true,
        column: "mean_episode_len",
        scale: 1.0,
        y_max: None,
    },
    Metric {
        name: "intervention",
        title: "Intervention ratio per training episode (its expert steps over its steps)",
        y_label: "intervention ratio (%)",
        from_eval: false,
        column: "episode_intervention_ratio",
        scale: 100.0,
        y_max: None,
    },
    Metric {
        name: "train_episode_length",
        title: "Training episode length (maximum length when completed with intervention)",
        y_label: "steps",
        from_eval: false,
        column: "train_episode_len",
        scale: 1.0,
        y_max: None,
    },
];

/// The key of a series: method and variant indices.
type Key = (usize, usize);

fn method_color(m: agents::Method) -> RGBColor {
    match m.as_str() {
        "gains" => RGBColor(214, 39, 40),
        "rlif" => RGBColor(31, 119, 180),
        "hil-serl" => RGBColor(44, 160, 44),
        "awac" => RGBColor(255, 127, 14),
        "sirius" => RGBColor(148, 103, 189),
        "ibrl" => RGBColor(140, 86, 75),
        _ => RGBColor(100, 100, 100),
    }
}

const VARIANT_COLORS: &[RGBColor] = &[
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(148, 103, 189),
    RGBColor(188, 189, 34),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
    RGBColor(127, 127, 127),
];

struct Style<'a> {
    spec: &'a Spec,
}

impl Style<'_> {
    fn label(&self, (m, v): Key) -> String {
        let s = self.spec;
        let method = s.methods[m].as_str();
        match (s.methods.len(), s.variants.len()) {
            (_, 1) => method.to_string(),
            (1, _) => s.variants[v].label.clone(),
            _ => format!("{method} ({})", s.variants[v].label),
        }
    }

    fn color(&self, (m, v): Key) -> RGBColor {
        if self.spec.methods.len() == 1 && self.spec.variants.len() > 1 {
            VARIANT_COLORS[v % VARIANT_COLORS.len()]
        } else {
            method_color(self.spec.methods[m])
        }
    }

    fn dashed(&self, (_, v): Key) -> bool {
        self.spec.methods.len() > 1 && v > 0
    }
}

fn paper_value(
    map: &BTreeMap<String, f64>,
    task: &str,
    method: &str,
    variant: &str,
) -> Option<f64> {
    map.get(&format!("{task}.{method}.{variant}"))
        .or_else(|| map.get(&format!("{task}.{method}")))
        .copied()
}

fn fmt_ms((m, s): (f64, f64), digits: usize) -> String {
    if m.is_nan() {
        "–".into()
    } else {
        format!("{m:.digits$} ± {s:.digits$}")
    }
}

/// Reads the run folders and writes results.md, the CSVs and plots; returns a short summary.
pub fn write(spec: &Spec) -> Result<String> {
    let cells = spec.cells();
    let mut runs = Vec::new();
    let mut missing = Vec::new();
    for c in &cells {
        match crate::experiment::cell_state(spec, c)? {
            CellState::Finished => runs.push(load_run(spec, c)?),
            _ => missing.push(spec.cell_id(c)),
        }
    }
    // The protocol: the experiment's trials, evaluation seeds apart from training seeds.
    let ids: Vec<String> = runs.iter().map(|r| spec.cell_id(&r.cell)).collect();
    for (r, id) in runs.iter().zip(&ids) {
        if r.eval_trials != spec.eval_trials {
            bail!(
                "{id}: evaluated with {} trials, the experiment asks {}",
                r.eval_trials,
                spec.eval_trials
            );
        }
    }
    let seeds: Vec<RunSeeds> = runs
        .iter()
        .zip(&ids)
        .map(|(r, id)| RunSeeds {
            id,
            seed: r.seed,
            train_episodes: r.train_episodes(),
            evals: std::iter::once((r.eval_seed, r.eval_trials))
                .chain(r.robustness.as_ref().map(|x| (x.eval_seed, x.trials)))
                .collect(),
        })
        .collect();
    check_seeds_disjoint(&seeds).with_context(|| format!("the runs of {}", spec.out.display()))?;

    let method_ix = |m: agents::Method| spec.methods.iter().position(|x| *x == m).unwrap();
    let mut groups: Groups = BTreeMap::new();
    for r in &runs {
        let t = spec.tasks.iter().position(|x| *x == r.cell.task).unwrap();
        groups
            .entry((t, (method_ix(r.cell.method), r.cell.variant)))
            .or_default()
            .push(r);
    }
    let style = Style { spec };
    std::fs::create_dir_all(spec.out.join("curves"))?;
    std::fs::create_dir_all(spec.out.join("plots"))?;

    // Curves: CSV per task, one figure per metric with a panel per task.
    let mut panels: Vec<Vec<plot::Panel>> = vec![Vec::new(); METRICS.len()];
    for (ti, task) in spec.tasks.iter().enumerate() {
        let mut csv = String::from(
            "task,method,variant,env_steps,seeds,metric,mean,std,smoothed_mean,smoothed_std\n",
        );
        for (mi, m) in METRICS.iter().enumerate() {
            let name = m.name;
            let mut series = Vec::new();
            for ((t, key), rs) in &groups {
                if *t != ti {
                    continue;
                }
                let raw: Vec<Vec<(u64, f64)>> = rs
                    .iter()
                    .map(|r| {
                        r.series(
                            if m.from_eval { &r.eval } else { &r.metrics },
                            m.column,
                            m.scale,
                        )
                    })
                    .collect();
                let sm: Vec<Vec<(u64, f64)>> = raw.iter().map(|c| smooth(c, spec.smooth)).collect();
                let (raw_a, sm_a) = (across(&raw), across(&sm));
                for (a, b) in raw_a.iter().zip(&sm_a) {
                    let _ = writeln!(
                        csv,
                        "{},{},{},{},{},{name},{:.4},{:.4},{:.4},{:.4}",
                        task.name(),
                        spec.methods[key.0].as_str(),
                        spec.variants[key.1].name,
                        a.0,
                        rs.len(),
                        a.1,
                        a.2,
                        b.1,
                        b.2
                    );
                }
                series.push(plot::Series {
                    label: style.label(*key),
                    color: style.color(*key),
                    dashed: style.dashed(*key),
                    points: sm_a.iter().map(|&(x, m, s)| (x as f64, m, s)).collect(),
                });
            }
            panels[mi].push(plot::Panel {
                title: task.name().to_string(),
                series,
            });
        }
        crate::runfolder::write_nofollow(
            &spec.out.join("curves").join(format!("{}.csv", task.name())),
            csv,
        )?;
    }
    let n_seeds = spec.seeds.len();
    let name = format!("{}{}", spec.name, if spec.quick { " (quick)" } else { "" });
    let sub = format!(
        "{name}: mean ± std over {n_seeds} seeds; trailing mean of {} evaluations ({} trials each)",
        spec.smooth, spec.eval_trials
    );
    let bar_sub = format!("{name}: mean over {n_seeds} seeds, whisker ±1 std");
    for (mi, m) in METRICS.iter().enumerate().filter(|_| spec.trains) {
        plot::curves(
            &spec.out.join("plots").join(m.name),
            &plot::Curves {
                title: m.title,
                subtitle: &sub,
                x_label: "environment steps",
                y_label: m.y_label,
                y_min: None,
                y_max: m.y_max,
                panels: &panels[mi],
            },
        )?;
    }

    // The table and the bars.
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# {}{}\n\n{}\n\nMade by `gains report {}{}` from the run folders under `{}` \
         (`gains experiment` regenerates it). {} of {} runs finished{}.\n",
        spec.name,
        if spec.quick { " (quick preset)" } else { "" },
        spec.description,
        spec.file.display(),
        if spec.quick { " --quick" } else { "" },
        spec.out.join("runs").display(),
        runs.len(),
        cells.len(),
        if missing.is_empty() {
            String::new()
        } else {
            format!("; missing: {}", missing.join(", "))
        }
    );
    let _ = writeln!(
        md,
        "Protocol: success over {} autonomous trials (deterministic policy, no intervention) \
         at every evaluation point{}; evaluation episode seeds checked \
         disjoint from every training episode seed of the experiment ({} evaluation and {} \
         training episodes). Mean ± std (sample std) over seeds. Total violations: training \
         episodes that ended in a safety violation. Intervention ratio: expert-controlled \
         share of all training steps. Episode length: of the final evaluation's episodes (no \
         intervention). Curves: trailing mean over {} evaluation points (the paper's sliding \
         window is not given).\n",
        spec.eval_trials,
        if spec.eval_trials < 100 {
            " (fewer than the paper's 100)"
        } else {
            ""
        },
        seeds
            .iter()
            .flat_map(|s| &s.evals)
            .map(|e| u64::from(e.1))
            .sum::<u64>(),
        seeds.iter().map(|s| s.train_episodes).sum::<u64>(),
        spec.smooth
    );
    let mut success_bars = Vec::new();
    let mut violation_bars = Vec::new();
    for (ti, task) in spec.tasks.iter().enumerate() {
        let _ = writeln!(
            md,
            "## {} ({} env steps, evaluated every {})\n\n| method | variant | seeds | final success % | median | paper % | \
             steps to 90 % | total training violations | paper | intervention ratio | episode \
             length | wall time (s) |\n|---|---|---|---|---|---|---|---|---|---|---|---|",
            task.name(),
            spec.steps_for(*task),
            spec.eval_every_for(*task)
        );
        let mut sb = Vec::new();
        let mut vb = Vec::new();
        for ((t, key), rs) in &groups {
            if *t != ti {
                continue;
            }
            let (method, variant) = (spec.methods[key.0].as_str(), &spec.variants[key.1].name);
            let col = |f: fn(&Run) -> f64| rs.iter().map(|r| f(r)).collect::<Vec<_>>();
            let fs = mean_std(&col(Run::final_success));
            let fs_median = median(&col(Run::final_success));
            let wall = mean_std(&col(Run::wall_s));
            let vs = mean_std(&col(Run::total_violations));
            let ir = mean_std(&col(Run::intervention_ratio));
            let len = mean_std(&col(Run::final_episode_len));
            let reached: Vec<f64> = rs
                .iter()
                .filter_map(|r| r.steps_to_90().map(|s| s as f64))
                .collect();
            let s90 = if reached.is_empty() {
                "never".to_string()
            } else {
                format!(
                    "{:.0} ({} of {})",
                    mean_std(&reached).0,
                    reached.len(),
                    rs.len()
                )
            };
            let paper = paper_value(&spec.paper, task.name(), method, variant);
            let paper_v = paper_value(&spec.paper_violations, task.name(), method, variant);
            let opt = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v}"));
            let _ = writeln!(
                md,
                "| {method} | {variant} | {} | {} | {fs_median:.1} | {} | {s90} | {} | {} | {} | {} | {} |",
                rs.len(),
                fmt_ms(fs, 1),
                opt(paper),
                fmt_ms(vs, 1),
                opt(paper_v),
                fmt_ms(ir, 3),
                fmt_ms(len, 1),
                fmt_ms(wall, 0)
            );
            sb.push(plot::Bar {
                label: style.label(*key),
                color: style.color(*key),
                mean: fs.0,
                std: fs.1,
                paper,
            });
            vb.push(plot::Bar {
                label: style.label(*key),
                color: style.color(*key),
                mean: vs.0,
                std: vs.1,
                paper: paper_v,
            });
        }
        md.push('\n');
        success_bars.push(plot::BarGroup {
            title: task.name().to_string(),
            bars: sb,
        });
        violation_bars.push(plot::BarGroup {
            title: task.name().to_string(),
            bars: vb,
        });
    }
    if let Some(n) = &spec.paper_note {
        let _ = writeln!(md, "The paper's figures: {n}\n");
    }
    if let Some(trials) = spec.disturb_trials {
        robustness_section(spec, &groups, &style, trials, &bar_sub, &mut md)?;
    }
    if spec.trains && spec.value_distribution.is_some() {
        value_distribution_section(spec, &groups, &style, &mut md)?;
    }
    if !spec.trains {
        return finish(spec, md, runs.len(), cells.len());
    }
    plot::bars(
        &spec.out.join("plots").join("final_success"),
        &plot::Bars {
            title: "Final success",
            subtitle: &bar_sub,
            y_label: "final success (%)",
            y_max: Some(105.0),
            groups: &success_bars,
        },
    )?;
    plot::bars(
        &spec.out.join("plots").join("total_violations"),
        &plot::Bars {
            title: "Total safety violations over training",
            subtitle: &bar_sub,
            y_label: "violations",
            y_max: None,
            groups: &violation_bars,
        },
    )?;
    let _ = writeln!(md, "## Figures\n");
    for Metric { name, title, .. } in METRICS {
        let _ = writeln!(
            md,
            "- {title}: [plots/{name}.svg](plots/{name}.svg)\n  ![{name}](plots/{name}.png)"
        );
    }
    for (name, title) in [
        ("final_success", "Final success"),
        ("total_violations", "Total training violations"),
    ] {
        let _ = writeln!(
            md,
            "- {title}: [plots/{name}.svg](plots/{name}.svg)\n  ![{name}](plots/{name}.png)"
        );
    }
    let _ = writeln!(
        md,
        "\nCurves as CSV: `curves/<task>.csv` (mean and std over seeds per evaluation point, \
         raw and smoothed)."
    );
    finish(spec, md, runs.len(), cells.len())
}

fn finish(spec: &Spec, md: String, runs: usize, cells: usize) -> Result<String> {
    let path = spec.out.join("results.md");
    crate::runfolder::write_nofollow(&path, &md)?;
    Ok(format!(
        "report: {} ({runs} of {cells} runs), curves/, plots/ in {}",
        path.display(),
        spec.out.display()
    ))
}

type Groups<'a> = BTreeMap<(usize, Key), Vec<&'a Run>>;

/// Success of the final checkpoints under disturbance: a table per task, the average over
/// tasks, and bars.
fn robustness_section(
    spec: &Spec,
    groups: &Groups,
    style: &Style,
    trials: u32,
    bar_sub: &str,
    md: &mut String,
) -> Result<()> {
    let _ = writeln!(
        md,
        "## Robustness: the final checkpoints under disturbance\n\n{trials} trials per run \
         with the task's rule-based disturbance (`gains eval --disturb`: action noise at a \
         random step on Pick-Cube and Arrange-Boxes, noise or a forced move off the handle on \
         Open-Cabinet, doubled and inverted motion on Straighten-Rope, N_noise steps), env seed \
         = run seed + {}, part of the disjointness check above.\n\n| task | method | variant | \
         runs | success under disturbance % | paper % | undisturbed final success % |\n\
         |---|---|---|---|---|---|---|",
        crate::experiment::DISTURB_SEED_OFFSET
    );
    let mut bars: Vec<plot::BarGroup> = Vec::new();
    let mut per_key: BTreeMap<Key, Vec<f64>> = BTreeMap::new();
    for (ti, task) in spec.tasks.iter().enumerate() {
        let mut g = plot::BarGroup {
            title: task.name().to_string(),
            bars: Vec::new(),
        };
        for ((t, key), rs) in groups {
            if *t != ti {
                continue;
            }
            let v: Vec<f64> = rs
                .iter()
                .filter_map(|r| r.robustness.as_ref().map(|x| x.success))
                .collect();
            if v.is_empty() {
                continue;
            }
            let ms = mean_std(&v);
            per_key.entry(*key).or_default().push(ms.0);
            let (method, variant) = (spec.methods[key.0].as_str(), &spec.variants[key.1].name);
            let paper = paper_value(&spec.paper_robustness, task.name(), method, variant);
            let fin: Vec<f64> = rs.iter().map(|r| r.final_success()).collect();
            let _ = writeln!(
                md,
                "| {} | {method} | {variant} | {} | {} | {} | {} |",
                task.name(),
                v.len(),
                fmt_ms(ms, 1),
                paper.map_or("–".into(), |p| format!("{p}")),
                fmt_ms(mean_std(&fin), 1)
            );
            g.bars.push(plot::Bar {
                label: style.label(*key),
                color: style.color(*key),
                mean: ms.0,
                std: ms.1,
                paper,
            });
        }
        bars.push(g);
    }
    let _ = writeln!(
        md,
        "\nAverage over the tasks evaluated (mean of the tasks' means):\n\n| method | variant | \
         tasks | recovery success % |\n|---|---|---|---|"
    );
    for ((m, v), xs) in &per_key {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {:.1} |",
            spec.methods[*m].as_str(),
            spec.variants[*v].name,
            xs.len(),
            xs.iter().sum::<f64>() / xs.len() as f64
        );
    }
    if let Some(n) = &spec.paper_robustness_note {
        let _ = writeln!(md, "\nThe paper: {n}");
    }
    let _ = writeln!(
        md,
        "\n- Success under disturbance: [plots/robustness.svg](plots/robustness.svg)\n  \
         ![robustness](plots/robustness.png)\n"
    );
    std::fs::create_dir_all(spec.out.join("plots"))?;
    plot::bars(
        &spec.out.join("plots").join("robustness"),
        &plot::Bars {
            title: "Success under disturbance (final checkpoints)",
            subtitle: bar_sub,
            y_label: "success (%)",
            y_max: Some(105.0),
            groups: &bars,
        },
    )
}

/// The quantile fraction atom `j` of `k` stands for: the midpoint (2j + 1) / 2k.
fn tau_mid(j: usize, k: usize) -> f64 {
    (2 * j + 1) as f64 / (2 * k) as f64
}

/// The paper's "Distributional Q-value Estimates at Different Stages of Training": at each
/// stage's snapshot (`checkpoints/step_<N>.safetensors`), every critic's atoms at fixed states
/// (the first observations of evaluation episodes of one seed, the same for every run) with
/// the policy's deterministic action there, sorted into quantile functions; mean ± std over
/// seeds and states, a panel per method/variant and stage. Also `curves/value-distribution.csv`
/// (every atom) and a table of the actor's Q and the pessimistic score per stage.
fn value_distribution_section(
    spec: &Spec,
    groups: &Groups,
    style: &Style,
    md: &mut String,
) -> Result<()> {
    let vd = spec
        .value_distribution
        .as_ref()
        .expect("checked by the caller");
    let n_states = vd.states.unwrap_or(4);
    let mut csv = String::from("task,method,variant,seed,stage,state,critic,k,tau,atom\n");
    let _ = writeln!(
        md,
        "## Value distribution at stages of training\n\nEvery critic's atoms, sorted, at {n_states} \
         fixed states (the first observations of evaluation episodes 0–{} of one evaluation \
         seed per task) with the policy's deterministic action there, from the snapshot each \
         run keeps at the stage; mean ± std over seeds and states. Q: the actor's (min over \
         critics of the atoms' mean); score: pessimistic exploration's (atoms with τ ≤ τ_th).\n\n\
         | task | method | variant | env steps | Q | score | lowest atom | highest atom |\n\
         |---|---|---|---|---|---|---|---|",
        n_states - 1
    );
    let mut panels = Vec::new();
    // Runs that finished before the stages were asked for have no snapshots: named, left out.
    let mut without = Vec::new();
    for ((ti, key), rs) in groups {
        if rs
            .first()
            .is_none_or(|r| !r.cell.method.algorithm().has_critics())
        {
            continue;
        }
        let task = spec.tasks[*ti];
        let spread = simhost::Spread::Standard;
        let states = crate::inprocess::start_observations(task, spread, rs[0].eval_seed, n_states)?;
        let (method, variant) = (spec.methods[key.0].as_str(), &spec.variants[key.1].name);
        for &stage in &vd.stages {
            // Per critic and atom: the sorted values over runs x states.
            let mut per: Vec<Vec<Vec<f64>>> = Vec::new();
            let (mut q, mut lo, mut min, mut max) = (vec![], vec![], vec![], vec![]);
            for r in rs {
                let dir = spec.cell_dir(&r.cell);
                let ck = dir
                    .join("checkpoints")
                    .join(agents::checkpoint::snapshot_file(stage));
                if !ck.exists() {
                    without.push(format!("{} at {stage}", spec.cell_id(&r.cell)));
                    continue;
                }
                let (cfg, read) = crate::inprocess::value_distribution(&dir, &ck, &states)?;
                let k = cfg.atoms();
                for (si, (atoms, readout)) in read.iter().enumerate() {
                    q.push(f64::from(readout.q));
                    lo.push(f64::from(readout.lower_tail));
                    min.push(atoms.iter().copied().fold(f32::INFINITY, f32::min).into());
                    max.push(
                        atoms
                            .iter()
                            .copied()
                            .fold(f32::NEG_INFINITY, f32::max)
                            .into(),
                    );
                    for (m, c) in atoms.chunks_exact(k).enumerate() {
                        let mut sorted = c.to_vec();
                        sorted.sort_by(f32::total_cmp);
                        if per.len() <= m {
                            per.push(vec![Vec::new(); k]);
                        }
                        for (j, &z) in sorted.iter().enumerate() {
                            per[m][j].push(f64::from(z));
                            let _ = writeln!(
                                csv,
                                "{},{method},{variant},{},{stage},{si},{},{j},{:.4},{z:.4}",
                                task.name(),
                                r.cell.seed,
                                m + 1,
                                tau_mid(j, k)
                            );
                        }
                    }
                }
            }
            if q.is_empty() {
                continue;
            }
            let ms = |v: &[f64]| fmt_ms(mean_std(v), 2);
            let _ = writeln!(
                md,
                "| {} | {method} | {variant} | {stage} | {} | {} | {} | {} |",
                task.name(),
                ms(&q),
                ms(&lo),
                ms(&min),
                ms(&max)
            );
            let series = per
                .iter()
                .enumerate()
                .map(|(m, atoms)| plot::Series {
                    label: format!("critic {}", m + 1),
                    color: VARIANT_COLORS[m % VARIANT_COLORS.len()],
                    dashed: m > 0,
                    points: atoms
                        .iter()
                        .enumerate()
                        .map(|(j, v)| {
                            let (mean, sd) = mean_std(v);
                            (tau_mid(j, atoms.len()), mean, sd)
                        })
                        .collect(),
                })
                .collect();
            panels.push(plot::Panel {
                title: format!("{} {}: {stage} steps", task.name(), style.label(*key)),
                series,
            });
        }
    }
    md.push('\n');
    if !without.is_empty() {
        let _ = writeln!(
            md,
            "Left out, no snapshot there (trained before these stages were asked for): {}.\n",
            without.join(", ")
        );
    }
    crate::runfolder::write_nofollow(&spec.out.join("curves").join("value-distribution.csv"), csv)?;
    let lows = panels
        .iter()
        .flat_map(|p| &p.series)
        .flat_map(|s| &s.points)
        .map(|p| p.1 - p.2)
        .fold(0.0, f64::min);
    plot::curves(
        &spec.out.join("plots").join("value-distribution"),
        &plot::Curves {
            title: "Value distribution at stages of training",
            subtitle: &format!(
                "{}: each critic's sorted atoms at {n_states} fixed states, mean ± std over seeds and states",
                spec.name
            ),
            x_label: "quantile fraction τ",
            y_label: "return atom",
            y_min: Some(lows * 1.1),
            y_max: None,
            panels: &panels,
        },
    )?;
    let _ = writeln!(
        md,
        "![value distribution](plots/value-distribution.png) ([SVG](plots/value-distribution.svg); \
         every atom: `curves/value-distribution.csv`)\n"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_seed_check_passes_distinct_seeds_and_catches_a_shared_one() {
        let run = |id, seed| RunSeeds {
            id,
            seed,
            train_episodes: 400,
            evals: vec![(seed + INPROCESS_EVAL_SEED_OFFSET, 100)],
        };
        check_seeds_disjoint(&[run("a", 0), run("b", 1), run("c", 2)]).unwrap();
        // b trains on the env seed that a evaluates on.
        let e = check_seeds_disjoint(&[run("a", 0), run("b", INPROCESS_EVAL_SEED_OFFSET)])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("not disjoint") && e.contains("a evaluates"),
            "{e}"
        );
        // An evaluation on the training env seed itself: episode seeds coincide.
        let mut same = run("d", 7);
        same.evals = vec![(7, 100)];
        let e = check_seeds_disjoint(&[same]).unwrap_err().to_string();
        assert!(e.contains("not disjoint"), "{e}");
    }

    #[test]
    fn the_median_of_odd_and_even_counts() {
        assert_eq!(median(&[85.0, 99.0, 87.0]), 87.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn smoothing_is_a_trailing_mean_and_across_keeps_common_points() {
        let v = vec![(1, 0.0), (2, 3.0), (3, 6.0), (4, 9.0)];
        assert_eq!(smooth(&v, 3), vec![(1, 0.0), (2, 1.5), (3, 3.0), (4, 6.0)]);
        let a = across(&[v.clone(), v[..2].to_vec()]);
        assert_eq!(a.len(), 2);
        assert_eq!(a[1], (2, 3.0, 0.0));
        assert_eq!(mean_std(&[1.0, 3.0]), (2.0, 2f64.sqrt()));
    }
}
