//! The figures of `gains report`, drawn with plotters as PNG and SVG alike: curves (mean with
//! a shaded ±std band, one panel per task, a shared legend on top) and bars (mean with a ±std
//! whisker and the paper's figure as a black bar across).
//!
//! Text is laid out with ab_glyph from a TrueType file found at run time: `$GAINS_FONT`, else
//! DejaVu Sans (Debian's fonts-dejavu-core) or Liberation Sans where the system has them.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;

const FONT: &str = "sans-serif";

const FONT_FILES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
];

/// Registers the font once per process (an error names where it looked).
pub fn ensure_font() -> Result<()> {
    static DONE: OnceLock<std::result::Result<PathBuf, String>> = OnceLock::new();
    let r = DONE.get_or_init(|| {
        let mut tried: Vec<PathBuf> = Vec::new();
        if let Some(p) = std::env::var_os("GAINS_FONT") {
            tried.push(PathBuf::from(p));
        }
        tried.extend(FONT_FILES.iter().map(PathBuf::from));
        for p in &tried {
            let Ok(bytes) = std::fs::read(p) else {
                continue;
            };
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font(FONT, FontStyle::Normal, bytes).is_ok() {
                return Ok(p.clone());
            }
        }
        Err(format!(
            "no TrueType font for the plots' text: looked at {}. Install one (Debian: \
             apt-get install fonts-dejavu-core) or set GAINS_FONT=/path/to/font.ttf",
            tried
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ))
    });
    r.as_ref().map(|_| ()).map_err(|e| anyhow!("{e}"))
}

fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("drawing: {e}")
}

/// One line of a panel: points are (x, mean, std).
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub color: RGBColor,
    pub dashed: bool,
    pub points: Vec<(f64, f64, f64)>,
}

#[derive(Clone, Debug)]
pub struct Panel {
    pub title: String,
    pub series: Vec<Series>,
}

/// A figure of curve panels.
pub struct Curves<'a> {
    pub title: &'a str,
    /// A second, smaller line under the title (what is averaged, smoothing).
    pub subtitle: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    /// Lower end of the y axis (`None`: 0).
    pub y_min: Option<f64>,
    /// Upper end of the y axis (`None`: the data's maximum, mean + std, with headroom).
    pub y_max: Option<f64>,
    pub panels: &'a [Panel],
}

#[derive(Clone, Debug)]
pub struct Bar {
    pub label: String,
    pub color: RGBColor,
    pub mean: f64,
    pub std: f64,
    pub paper: Option<f64>,
}

#[derive(Clone, Debug)]
pub struct BarGroup {
    pub title: String,
    pub bars: Vec<Bar>,
}

pub struct Bars<'a> {
    pub title: &'a str,
    pub subtitle: &'a str,
    pub y_label: &'a str,
    pub y_max: Option<f64>,
    pub groups: &'a [BarGroup],
}

const PANEL_W: u32 = 620;
const PANEL_H: u32 = 430;

fn grid(n: usize) -> (usize, usize) {
    let cols = n.clamp(1, 2);
    (n.div_ceil(cols).max(1), cols)
}

/// Legend entries: (label, colour, dashed, a paper marker) in order of first appearance.
type Entry = (String, RGBColor, bool);

fn legend_height(entries: usize) -> u32 {
    // Title and subtitle lines plus about three entries a row at two panels' width.
    82 + 26 * entries.div_ceil(3).max(1) as u32
}

/// Title and legend across the top; returns the area below.
fn header<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    (title, subtitle): (&str, &str),
    entries: &[Entry],
    paper_marker: bool,
) -> Result<DrawingArea<DB, Shift>> {
    let n = entries.len() + usize::from(paper_marker);
    let (top, body) = root.split_vertically(legend_height(n));
    let width = top.dim_in_pixel().0 as i32;
    top.draw(&Text::new(
        title.to_string(),
        (14, 10),
        (FONT, 23).into_font().color(&BLACK),
    ))
    .map_err(err)?;
    top.draw(&Text::new(
        subtitle.to_string(),
        (14, 40),
        (FONT, 15).into_font().color(&RGBColor(90, 90, 90)),
    ))
    .map_err(err)?;
    let font: TextStyle = (FONT, 17).into_font().color(&BLACK);
    let (mut x, mut y) = (18i32, 68i32);
    let mut items: Vec<(String, RGBColor, bool, bool)> = entries
        .iter()
        .map(|(l, c, d)| (l.clone(), *c, *d, false))
        .collect();
    if paper_marker {
        items.push(("the paper".into(), BLACK, false, true));
    }
    for (label, color, dashed, marker) in items {
        let (tw, _) = top.estimate_text_size(&label, &font).map_err(err)?;
        let w = 44 + tw as i32 + 26;
        if x + w > width - 10 && x > 18 {
            x = 18;
            y += 26;
        }
        let style = color.stroke_width(if marker { 5 } else { 3 });
        if dashed {
            for k in 0..3 {
                let x0 = x + k * 13;
                top.draw(&PathElement::new(vec![(x0, y + 9), (x0 + 8, y + 9)], style))
                    .map_err(err)?;
            }
        } else {
            top.draw(&PathElement::new(vec![(x, y + 9), (x + 34, y + 9)], style))
                .map_err(err)?;
        }
        top.draw(&Text::new(label, (x + 42, y), font.clone()))
            .map_err(err)?;
        x += w;
    }
    Ok(body)
}

fn legend_entries<'a>(series: impl Iterator<Item = (&'a str, RGBColor, bool)>) -> Vec<Entry> {
    let mut v: Vec<Entry> = Vec::new();
    for (l, c, d) in series {
        if !v.iter().any(|(x, _, _)| x == l) {
            v.push((l.to_string(), c, d));
        }
    }
    v
}

fn draw_curves<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, f: &Curves) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let entries = legend_entries(
        f.panels
            .iter()
            .flat_map(|p| &p.series)
            .map(|s| (s.label.as_str(), s.color, s.dashed)),
    );
    let body = header(&root, (f.title, f.subtitle), &entries, false)?;
    let areas = body.split_evenly(grid(f.panels.len()));
    for (area, panel) in areas.iter().zip(f.panels) {
        let pts = || panel.series.iter().flat_map(|s| &s.points);
        let x_max = pts().map(|p| p.0).fold(1.0, f64::max);
        let y_min = f.y_min.unwrap_or(0.0);
        let y_max = f.y_max.unwrap_or_else(|| {
            let m = pts().map(|p| p.1 + p.2).fold(0.0, f64::max);
            if m > 0.0 { m * 1.1 } else { 1.0 }
        });
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, (FONT, 21))
            .margin(12)
            .x_label_area_size(48)
            .y_label_area_size(62)
            .build_cartesian_2d(0f64..x_max, y_min..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(f.x_label)
            .y_desc(f.y_label)
            .label_style((FONT, 15))
            .axis_desc_style((FONT, 17))
            .x_labels(6)
            .y_labels(6)
            .y_label_formatter(&tick)
            .x_label_formatter(&|x| {
                if x_max >= 2000.0 {
                    format!("{}k", (x / 100.0).round() / 10.0)
                } else if x_max <= 1.0 {
                    format!("{x:.1}")
                } else {
                    format!("{x:.0}")
                }
            })
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(err)?;
        for s in &panel.series {
            if s.points.len() > 1 && s.points.iter().any(|p| p.2 > 0.0) {
                let mut band: Vec<(f64, f64)> = s
                    .points
                    .iter()
                    .map(|&(x, m, sd)| (x, (m + sd).min(y_max)))
                    .collect();
                band.extend(
                    s.points
                        .iter()
                        .rev()
                        .map(|&(x, m, sd)| (x, (m - sd).max(y_min))),
                );
                chart
                    .draw_series(std::iter::once(Polygon::new(
                        band,
                        s.color.mix(0.2).filled(),
                    )))
                    .map_err(err)?;
            }
        }
        for s in &panel.series {
            let line = s.points.iter().map(|&(x, m, _)| (x, m));
            let style = s.color.stroke_width(2);
            if s.dashed {
                chart
                    .draw_series(DashedLineSeries::new(line, 8, 5, style))
                    .map_err(err)?;
            } else {
                chart
                    .draw_series(LineSeries::new(line, style))
                    .map_err(err)?;
            }
            if s.points.len() == 1 {
                let (x, m, _) = s.points[0];
                chart
                    .draw_series(std::iter::once(Circle::new((x, m), 4, s.color.filled())))
                    .map_err(err)?;
            }
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

fn draw_bars<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, f: &Bars) -> Result<()> {
    root.fill(&WHITE).map_err(err)?;
    let entries = legend_entries(
        f.groups
            .iter()
            .flat_map(|g| &g.bars)
            .map(|b| (b.label.as_str(), b.color, false)),
    );
    let any_paper = f
        .groups
        .iter()
        .flat_map(|g| &g.bars)
        .any(|b| b.paper.is_some());
    let body = header(&root, (f.title, f.subtitle), &entries, any_paper)?;
    let areas = body.split_evenly(grid(f.groups.len()));
    for (area, g) in areas.iter().zip(f.groups) {
        let n = g.bars.len().max(1) as f64;
        let y_max = f.y_max.unwrap_or_else(|| {
            let m = g
                .bars
                .iter()
                .map(|b| (b.mean + b.std).max(b.paper.unwrap_or(0.0)))
                .fold(0.0, f64::max);
            if m > 0.0 { m * 1.15 } else { 1.0 }
        });
        let mut chart = ChartBuilder::on(area)
            .caption(&g.title, (FONT, 21))
            .margin(12)
            .x_label_area_size(12)
            .y_label_area_size(62)
            .build_cartesian_2d(0f64..n, 0f64..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .y_desc(f.y_label)
            .label_style((FONT, 15))
            .axis_desc_style((FONT, 17))
            .y_labels(6)
            .y_label_formatter(&tick)
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(err)?;
        for (i, b) in g.bars.iter().enumerate() {
            let x = i as f64;
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(x + 0.15, 0.0), (x + 0.85, b.mean)],
                    b.color.mix(0.85).filled(),
                )))
                .map_err(err)?;
            if b.std > 0.0 {
                let (lo, hi) = ((b.mean - b.std).max(0.0), (b.mean + b.std).min(y_max));
                for path in [
                    vec![(x + 0.5, lo), (x + 0.5, hi)],
                    vec![(x + 0.4, lo), (x + 0.6, lo)],
                    vec![(x + 0.4, hi), (x + 0.6, hi)],
                ] {
                    chart
                        .draw_series(std::iter::once(PathElement::new(
                            path,
                            BLACK.stroke_width(2),
                        )))
                        .map_err(err)?;
                }
            }
            if let Some(p) = b.paper {
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(x + 0.1, p.min(y_max)), (x + 0.9, p.min(y_max))],
                        BLACK.stroke_width(5),
                    )))
                    .map_err(err)?;
            }
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("{:.1}", b.mean),
                    (x + 0.2, (b.mean + b.std).min(y_max) + 0.02 * y_max),
                    (FONT, 15).into_font().color(&BLACK),
                )))
                .map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

fn size(panels: usize, entries: usize) -> (u32, u32) {
    let (rows, cols) = grid(panels);
    (
        // One panel: wide enough for the subtitle.
        (PANEL_W * cols as u32).max(780),
        PANEL_H * rows as u32 + legend_height(entries + 1),
    )
}

/// Writes `<stem>.png` and `<stem>.svg`.
pub fn curves(stem: &Path, f: &Curves) -> Result<()> {
    ensure_font()?;
    let n = f
        .panels
        .iter()
        .flat_map(|p| &p.series)
        .map(|s| &s.label)
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    let dim = size(f.panels.len(), n);
    let png = stem.with_extension("png");
    draw_curves(BitMapBackend::new(&png, dim).into_drawing_area(), f)
        .with_context(|| format!("drawing {}", png.display()))?;
    let svg = stem.with_extension("svg");
    draw_curves(SVGBackend::new(&svg, dim).into_drawing_area(), f)
        .with_context(|| format!("drawing {}", svg.display()))
}

/// Writes `<stem>.png` and `<stem>.svg`.
pub fn bars(stem: &Path, f: &Bars) -> Result<()> {
    ensure_font()?;
    let n = f
        .groups
        .iter()
        .flat_map(|g| &g.bars)
        .map(|b| &b.label)
        .collect::<std::collections::BTreeSet<_>>()
        .len();
    let dim = size(f.groups.len(), n);
    let png = stem.with_extension("png");
    draw_bars(BitMapBackend::new(&png, dim).into_drawing_area(), f)
        .with_context(|| format!("drawing {}", png.display()))?;
    let svg = stem.with_extension("svg");
    draw_bars(SVGBackend::new(&svg, dim).into_drawing_area(), f)
        .with_context(|| format!("drawing {}", svg.display()))
}

/// A y tick: whole numbers without decimals (they crowded the axis), small ones with two.
fn tick(y: &f64) -> String {
    if y.abs() >= 10.0 || y.fract() == 0.0 {
        format!("{y:.0}")
    } else {
        format!("{y:.2}")
    }
}
