//! The report's plots, drawn with plotters: each one as SVG (for `report.md` and
//! `report.html`) and as PNG beside it (for places that do not render SVG). Text is drawn with
//! Debian's DejaVu Sans (`fonts-dejavu-core`, which `scripts/setup.sh` installs).
//!
//! - learning curves: per subject and learner, the normalised score after each training stage
//!   (0 = the better fixed policy, 1 = the oracle) with its 95% interval as a band (labelled with
//!   what it is over: learner seeds and evaluation trials; no band over fewer than three values),
//!   the face ceiling as a line, one legend under the panels;
//! - the normalised score against the face's in-play AUC, one point per subject and learner with
//!   its interval, the face ceiling's score beside them;
//! - each cross-subject job as an annotated heat map of normalised scores with a colour scale.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::findings::cross_subject::JobReport;
use crate::run::results::{StudyResults, SubjectResult};
use crate::subjects::baselines::Estimate;

/// Where Debian's `fonts-dejavu-core` puts the face the plots are lettered in.
pub const FONT_FILE: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("the plots' font {FONT_FILE}: {0} (Debian's fonts-dejavu-core; scripts/setup.sh installs it)")]
    Font(String),
    #[error("plot {path}: {message}")]
    Draw { path: String, message: String },
}

fn register_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let bytes = std::fs::read(FONT_FILE).map_err(|e| e.to_string())?;
            // plotters keeps a registered face for the process's life.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).map_err(|_| "not a font".to_string())
        })
        .clone()
        .map_err(PlotError::Font)
}

/// A plot that can be drawn on any backend.
pub trait Plot {
    fn size_px(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String>;
}

/// Writes `plot` as `<dir>/<name>.svg` and `<dir>/<name>.png`; returns the SVG's text.
pub fn write_plot(plot: &impl Plot, dir: &Path, name: &str) -> Result<String, PlotError> {
    register_font()?;
    let fail = |path: &Path, message: String| PlotError::Draw { path: path.display().to_string(), message };
    let svg_path = dir.join(format!("{name}.svg"));
    let mut svg = String::new();
    {
        let area = SVGBackend::with_string(&mut svg, plot.size_px()).into_drawing_area();
        plot.draw(&area).map_err(|e| fail(&svg_path, e))?;
        area.present().map_err(|e| fail(&svg_path, e.to_string()))?;
    }
    std::fs::write(&svg_path, &svg).map_err(|e| fail(&svg_path, e.to_string()))?;
    let png_path: PathBuf = dir.join(format!("{name}.png"));
    {
        let area = BitMapBackend::new(&png_path, plot.size_px()).into_drawing_area();
        plot.draw(&area).map_err(|e| fail(&png_path, e))?;
        area.present().map_err(|e| fail(&png_path, e.to_string()))?;
    }
    Ok(svg)
}

/// Points with their intervals as vertical bars, `(x, value, low, high)`, and a grey reference
/// line at `reference` across `x_span` (`study sweep`'s and `study power`'s plots).
pub(crate) fn interval_marks<DB: DrawingBackend>(
    chart: &mut ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    points: impl Iterator<Item = (f64, f64, f64, f64)>,
    reference: f64,
    x_span: (f64, f64),
) -> Result<(), String> {
    let colour = RGBColor(0, 90, 200);
    for (x, value, low, high) in points {
        chart
            .draw_series(std::iter::once(PathElement::new(vec![(x, low), (x, high)], colour.stroke_width(2))))
            .map_err(|e| e.to_string())?;
        chart.draw_series(std::iter::once(Circle::new((x, value), 5, colour.filled()))).map_err(|e| e.to_string())?;
    }
    let line = vec![(x_span.0, reference), (x_span.1, reference)];
    chart.draw_series(std::iter::once(PathElement::new(line, BLACK.mix(0.4)))).map_err(|e| e.to_string())?;
    Ok(())
}

fn text(size: u32) -> TextStyle<'static> {
    ("sans-serif", size).into_font().color(&BLACK)
}

/// The references drawn on the normalised scale: 0 is the better fixed policy, 1 the oracle,
/// and the face ceiling where the subject has one. Random and the worse fixed policy are left
/// off: they sit far below 0 and would set the scale.
fn references(s: &SubjectResult) -> Vec<(RGBColor, f64)> {
    let mut refs = vec![(ORACLE_COLOUR, 1.0), (FLOOR_COLOUR, 0.0)];
    if let Some(face) = s.face_ceiling.as_ref().and_then(|f| Scale::of(s).map(|k| k.score(f.mean))) {
        refs.push((CEILING_COLOUR, face));
    }
    refs
}

const ORACLE_COLOUR: RGBColor = RGBColor(0, 130, 0);
const FLOOR_COLOUR: RGBColor = RGBColor(0, 90, 200);
const CEILING_COLOUR: RGBColor = RGBColor(170, 0, 170);

/// A subject's normalised scale: 0 at the better of always-human and always-autopilot, 1 at
/// the oracle; `None` where the oracle is not above the floor.
#[derive(Debug, Clone, Copy)]
struct Scale {
    floor: f64,
    span: f64,
}

impl Scale {
    fn of(s: &SubjectResult) -> Option<Self> {
        let floor = s.always_human.mean.max(s.always_autopilot.mean);
        let span = s.oracle.mean - floor;
        (span > 1e-9).then_some(Self { floor, span })
    }

    fn score(&self, reward: f64) -> f64 {
        (reward - self.floor) / self.span
    }
}

/// Learning curves on the normalised scale (0 = the better fixed policy, 1 = the oracle, the
/// face ceiling as a line), one panel per subject: the study's primary learner and each of its
/// `[learners.*]` with 95% bands, one legend for every panel below them, off the data.
#[derive(Debug)]
pub struct LearningCurves<'a>(pub &'a StudyResults);

const PANEL_PX: (u32, u32) = (420, 300);
/// The legend's row under the panels.
const LEGEND_ROW_PX: u32 = 22;
/// A panel's vertical range at most: a subject with little headroom would otherwise stretch it
/// past reading.
const SCALE_LIMITS: (f64, f64) = (-2.0, 2.0);

/// The learners' colours: the primary's first, then each compared learner's by name.
const LEARNER_COLOURS: [RGBColor; 4] =
    [RGBColor(200, 30, 30), RGBColor(40, 40, 40), RGBColor(0, 150, 150), RGBColor(150, 90, 0)];

/// Every learner of `results` as (name, colour, its results), the primary first.
fn learners(results: &StudyResults) -> Vec<(String, RGBColor, &StudyResults)> {
    let primary =
        results.learning_signal.as_ref().map_or("learner".to_string(), |p| p.learning_signal.name().to_string());
    std::iter::once((primary, results))
        .chain(results.learners.iter().map(|(name, r)| (name.clone(), r)))
        .enumerate()
        .map(|(i, (name, r))| (name, LEARNER_COLOURS[i % LEARNER_COLOURS.len()], r))
        .collect()
}

/// What a band is over, for its label: `5 seeds x 10 trials`.
fn band_over(e: &Estimate) -> String {
    match e.over {
        Some(o) if o.learner_seeds > 0 => format!("{} seeds x {} trials", o.learner_seeds, o.evaluation_trials),
        Some(o) => format!("{} trials", o.evaluation_trials),
        None => format!("{} values", e.n),
    }
}

/// The legend's entries: each learner (with what its band is over), then the references.
fn legend_entries(results: &StudyResults) -> Vec<(String, RGBColor, u32)> {
    let mut entries: Vec<(String, RGBColor, u32)> = learners(results)
        .into_iter()
        .map(|(name, colour, r)| {
            let first = r.subjects.iter().find_map(|s| s.stages.first());
            let label = match first {
                Some(e) if has_band(e) => format!("{name} (95% band over {})", band_over(e)),
                _ => format!("{name} (no band: fewer than 3 values)"),
            };
            (label, colour, 2)
        })
        .collect();
    entries.push(("oracle (1)".into(), ORACLE_COLOUR, 1));
    entries.push(("better fixed policy (0): the better of always human and always autopilot".into(), FLOOR_COLOUR, 1));
    entries.push(("face ceiling".into(), CEILING_COLOUR, 1));
    entries
}

impl LearningCurves<'_> {
    fn columns(&self) -> usize {
        self.0.subjects.len().clamp(1, 3)
    }

    fn legend_rows(&self) -> u32 {
        legend_entries(self.0).len().div_ceil(self.columns()) as u32
    }
}

impl Plot for LearningCurves<'_> {
    fn size_px(&self) -> (u32, u32) {
        let rows = self.0.subjects.len().div_ceil(self.columns()).max(1);
        (PANEL_PX.0 * self.columns() as u32, PANEL_PX.1 * rows as u32 + LEGEND_ROW_PX * self.legend_rows() + 8)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String> {
        area.fill(&WHITE).map_err(|e| e.to_string())?;
        let rows = self.0.subjects.len().div_ceil(self.columns()).max(1);
        let (panels_area, legend_area) = area.split_vertically(PANEL_PX.1 * rows as u32);
        let panels = panels_area.split_evenly((rows, self.columns()));
        let learners = learners(self.0);
        for (k, (subject, panel)) in self.0.subjects.iter().zip(panels.iter()).enumerate() {
            let curves: Vec<(RGBColor, &SubjectResult)> =
                learners.iter().filter_map(|(_, colour, r)| r.subjects.get(k).map(|s| (*colour, s))).collect();
            draw_curve(subject, &curves, panel).map_err(|e| format!("{}: {e}", subject.subject))?;
        }
        let (columns, column_px) = (self.columns(), PANEL_PX.0 as i32);
        for (i, (label, colour, width)) in legend_entries(self.0).into_iter().enumerate() {
            let (row, column) = ((i / columns) as i32, (i % columns) as i32);
            let (x, y) = (12 + column * column_px, 4 + row * LEGEND_ROW_PX as i32 + LEGEND_ROW_PX as i32 / 2);
            legend_area
                .draw(&PathElement::new([(x, y), (x + 22, y)], colour.stroke_width(width + 1)))
                .map_err(|e| e.to_string())?;
            legend_area.draw(&Text::new(label, (x + 28, y - 6), text(11))).map_err(|e| e.to_string())?;
        }
        Ok(())
    }
}

/// A band exists only over at least three values and a finite interval.
fn has_band(e: &Estimate) -> bool {
    e.ci95.is_finite() && e.n >= 3
}

fn draw_curve<DB: DrawingBackend>(
    s: &SubjectResult,
    curves: &[(RGBColor, &SubjectResult)],
    area: &DrawingArea<DB, Shift>,
) -> Result<(), String> {
    let stages = s.stages.len().max(1);
    let Some(scale) = Scale::of(s) else {
        let caption = format!(
            "{} ({}): the oracle is not above the better fixed policy; nothing to normalise",
            s.subject, s.name
        );
        return area.draw(&Text::new(caption, (10, 20), text(11))).map_err(|e| e.to_string());
    };
    let mut values: Vec<f64> = curves
        .iter()
        .flat_map(|(_, c)| {
            c.stages
                .iter()
                .filter(|e| has_band(e))
                .flat_map(|e| [scale.score(e.mean - e.ci95), scale.score(e.mean + e.ci95)])
        })
        .filter(|v| v.is_finite())
        .collect();
    values.extend(curves.iter().flat_map(|(_, c)| c.stages.iter().map(|e| scale.score(e.mean))));
    values.extend(references(s).iter().map(|(_, v)| *v));
    let (lo, hi) = values.iter().fold((0.0_f64, 1.0_f64), |(a, b), v| (a.min(*v), b.max(*v)));
    let (lo, hi) = (lo.max(SCALE_LIMITS.0), hi.min(SCALE_LIMITS.1));
    let pad = (hi - lo) * 0.08;
    let headroom = if s.normalised_score.is_some() { "" } else { "; headroom not significant" };
    let mut chart = ChartBuilder::on(area)
        .caption(format!("{} ({}), in-play AUC {:.2}{headroom}", s.subject, s.name, s.in_play_auc), text(14))
        .margin(8)
        .x_label_area_size(28)
        .y_label_area_size(40)
        .build_cartesian_2d(0.5..stages as f64 + 0.5, (lo - pad)..(hi + pad))
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_labels(stages.min(10))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| {
            // Rounded first, so that a tick just below zero does not read -0.0.
            let tenths = (y * 10.0).round() / 10.0;
            format!("{:.1}", if tenths == 0.0 { 0.0 } else { tenths })
        })
        .light_line_style(RGBColor(238, 238, 238))
        .x_desc("training stage")
        .y_desc("normalised score")
        .label_style(text(10))
        .draw()
        .map_err(|e| e.to_string())?;
    let x = |i: usize| i as f64 + 1.0;
    let clamp = |v: f64| v.clamp(lo - pad, hi + pad);
    for (colour, v) in references(s) {
        chart
            .draw_series(LineSeries::new([(0.5, v), (stages as f64 + 0.5, v)], colour.stroke_width(1)))
            .map_err(|e| e.to_string())?;
    }
    for &(colour, c) in curves {
        let band: Vec<(f64, f64)> = c
            .stages
            .iter()
            .enumerate()
            .filter(|(_, e)| has_band(e))
            .map(|(i, e)| (x(i), clamp(scale.score(e.mean + e.ci95))))
            .chain(
                c.stages
                    .iter()
                    .enumerate()
                    .rev()
                    .filter(|(_, e)| has_band(e))
                    .map(|(i, e)| (x(i), clamp(scale.score(e.mean - e.ci95)))),
            )
            .collect();
        if band.len() >= 4 {
            chart.draw_series(std::iter::once(Polygon::new(band, colour.mix(0.2)))).map_err(|e| e.to_string())?;
        }
        let points: Vec<(f64, f64)> =
            c.stages.iter().enumerate().map(|(i, e)| (x(i), clamp(scale.score(e.mean)))).collect();
        chart.draw_series(LineSeries::new(points.clone(), colour.stroke_width(2))).map_err(|e| e.to_string())?;
        chart.draw_series(points.into_iter().map(|p| Circle::new(p, 3, colour.filled()))).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// Normalised score against the face's in-play AUC, one point per subject and learner with its
/// interval, the face ceiling's score beside them: how much a face must show before blending pays.
#[derive(Debug)]
pub struct ScoreVsAuc<'a>(pub &'a StudyResults);

impl Plot for ScoreVsAuc<'_> {
    fn size_px(&self) -> (u32, u32) {
        (640, 440)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String> {
        area.fill(&WHITE).map_err(|e| e.to_string())?;
        let learners = learners(self.0);
        let interval = |s: &SubjectResult| s.normalised_score_ci95.filter(|c| c.is_finite()).unwrap_or(0.0);
        let scores: Vec<f64> = learners
            .iter()
            .flat_map(|(_, _, r)| r.subjects.iter())
            .flat_map(|s| {
                let ci = interval(s);
                s.normalised_score.map(|v| [v - ci, v + ci]).into_iter().flatten().chain(s.face_ceiling_score)
            })
            .collect();
        let lo = scores.iter().copied().fold(-0.2, f64::min) - 0.05;
        let hi = scores.iter().copied().fold(1.1, f64::max) + 0.05;
        let mut chart = ChartBuilder::on(area)
            .caption("normalised score against the face's AUC in play", text(15))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(0.45..1.08, lo..hi)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .light_line_style(RGBColor(238, 238, 238))
            .x_desc("in-play AUC (lost against not, confounders included, held out)")
            .y_desc("normalised score (0: better floor, 1: oracle)")
            .label_style(text(10))
            .draw()
            .map_err(|e| e.to_string())?;
        for level in [0.0, 1.0] {
            chart
                .draw_series(LineSeries::new([(0.45, level), (1.08, level)], BLACK.mix(0.4)))
                .map_err(|e| e.to_string())?;
        }
        let ceiling = RGBColor(170, 0, 170);
        for (l, (name, colour, results)) in learners.iter().enumerate() {
            let colour = *colour;
            let mut labelled = false;
            // Learners side by side at each subject's AUC.
            let offset = (l as f64 - (learners.len() as f64 - 1.0) / 2.0) * 0.006;
            for s in &results.subjects {
                let Some(score) = s.normalised_score else { continue };
                let (x, ci) = (s.in_play_auc + offset, interval(s));
                chart
                    .draw_series(std::iter::once(ErrorBar::new_vertical(
                        x,
                        score - ci,
                        score,
                        score + ci,
                        colour.filled(),
                        8,
                    )))
                    .map_err(|e| e.to_string())?;
                let points = chart
                    .draw_series(std::iter::once(Circle::new((x, score), 4, colour.filled())))
                    .map_err(|e| e.to_string())?;
                if !labelled {
                    labelled = true;
                    let over = s
                        .normalised_score_interval
                        .as_ref()
                        .map_or_else(String::new, |e| format!(" over {}", band_over(e)));
                    points
                        .label(format!("{name} (95% interval{over})"))
                        .legend(move |(x, y)| Circle::new((x + 8, y), 4, colour.filled()));
                }
                if l == 0 {
                    chart
                        .draw_series(std::iter::once(Text::new(s.name.clone(), (x + 0.008, score), text(10))))
                        .map_err(|e| e.to_string())?;
                }
            }
        }
        let mut labelled = false;
        for s in &self.0.subjects {
            if let Some(face) = s.face_ceiling_score {
                let points = chart
                    .draw_series(std::iter::once(Circle::new((s.in_play_auc, face), 4, ceiling.stroke_width(1))))
                    .map_err(|e| e.to_string())?;
                if !labelled {
                    labelled = true;
                    points
                        .label("face ceiling")
                        .legend(move |(x, y)| Circle::new((x + 8, y), 4, ceiling.stroke_width(1)));
                }
            }
        }
        chart
            .configure_series_labels()
            .label_font(text(10))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.3))
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .map_err(|e| e.to_string())
    }
}

/// A cross-subject job as a heat map: rows trained on, columns tested on.
#[derive(Debug)]
pub struct CrossSubjectMap<'a>(pub &'a JobReport);

impl CrossSubjectMap<'_> {
    fn axes(&self) -> (Vec<&str>, Vec<&Vec<String>>) {
        let mut tests: Vec<&str> = Vec::new();
        let mut rows: Vec<&Vec<String>> = Vec::new();
        for c in &self.0.cells {
            if !tests.contains(&c.test.as_str()) {
                tests.push(&c.test);
            }
            if !rows.contains(&&c.train) {
                rows.push(&c.train);
            }
        }
        (tests, rows)
    }
}

/// White at 0 (the better floor) to green at 1 (the oracle); grey where there is no score.
fn score_colour(score: Option<f64>) -> RGBColor {
    score.map_or(RGBColor(204, 204, 204), |s| {
        let v = s.clamp(0.0, 1.0);
        RGBColor((255.0 * (1.0 - v)) as u8, (255.0 - 85.0 * v) as u8, (255.0 * (1.0 - v)) as u8)
    })
}

impl Plot for CrossSubjectMap<'_> {
    fn size_px(&self) -> (u32, u32) {
        let (tests, rows) = self.axes();
        (260 + 90 * tests.len() as u32 + 90, 80 + 40 * rows.len() as u32 + 40)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), String> {
        area.fill(&WHITE).map_err(|e| e.to_string())?;
        let (tests, rows) = self.axes();
        let (width, _) = self.size_px();
        let (map, scale) = area.split_horizontally(width - 90);
        let row_label = |row: &Vec<String>| {
            if row.len() > 3 { format!("all but the tested ({})", row.len()) } else { row.join(", ") }
        };
        let mut chart = ChartBuilder::on(&map)
            .caption(format!("{:?}: trained on (rows), tested on (columns)", self.0.kind), text(14))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(170)
            .build_cartesian_2d(0..tests.len(), 0..rows.len())
            .map_err(|e| e.to_string())?;
        let labels_x: Vec<String> = tests.iter().map(|t| (*t).to_string()).collect();
        let labels_y: Vec<String> = rows.iter().map(|r| row_label(r)).collect();
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(tests.len() + 1)
            .y_labels(rows.len() + 1)
            .x_label_formatter(&|i| labels_x.get(*i).cloned().unwrap_or_default())
            .y_label_formatter(&|i| labels_y.get(*i).cloned().unwrap_or_default())
            .label_style(text(10))
            .draw()
            .map_err(|e| e.to_string())?;
        for (i, row) in rows.iter().enumerate() {
            for (j, test) in tests.iter().enumerate() {
                let Some(c) = self.0.cells.iter().find(|c| &c.train == *row && c.test == *test) else { continue };
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(j, i), (j + 1, i + 1)],
                        score_colour(c.normalised_score).filled(),
                    )))
                    .map_err(|e| e.to_string())?;
                let score = c.normalised_score.map_or("no headroom".to_string(), |s| format!("{s:.2}"));
                let label = format!("{:.0} ({score})", c.mean);
                let (x, y) = chart.backend_coord(&(j, i + 1));
                let (x2, y2) = chart.backend_coord(&(j + 1, i));
                map.draw(&Text::new(label, ((x + x2) / 2 - 30, (y + y2) / 2 - 5), text(10)))
                    .map_err(|e| e.to_string())?;
            }
        }
        draw_scale(&scale)
    }
}

/// The colour scale beside a heat map: normalised score 0 to 1.
fn draw_scale<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>) -> Result<(), String> {
    let mut chart = ChartBuilder::on(area)
        .margin_top(40)
        .margin_bottom(40)
        .margin_right(40)
        .y_label_area_size(30)
        .build_cartesian_2d(0.0..1.0, 0.0..1.0)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_labels(6)
        .y_desc("score")
        .label_style(text(9))
        .draw()
        .map_err(|e| e.to_string())?;
    let steps = 50;
    chart
        .draw_series((0..steps).map(|k| {
            let (a, b) = (k as f64 / steps as f64, (k + 1) as f64 / steps as f64);
            Rectangle::new([(0.0, a), (1.0, b)], score_colour(Some((a + b) / 2.0)).filled())
        }))
        .map_err(|e| e.to_string())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::findings::cross_subject::Cell;

    fn demo_results() -> StudyResults {
        let text = include_str!("../../tests/fixtures/demo-results-two-subjects.json");
        serde_json::from_str(text).expect("a demo's results.json")
    }

    fn is_png(path: &Path) -> bool {
        std::fs::read(path).is_ok_and(|b| b.len() > 2000 && b.starts_with(b"\x89PNG\r\n\x1a\n"))
    }

    #[test]
    fn learning_curves_carry_bands_and_labelled_references_in_svg_and_png() {
        let dir = tempfile::tempdir().expect("tempdir");
        let results = demo_results();
        let svg = write_plot(&LearningCurves(&results), dir.path(), "curves").expect("plot");
        for name in ["oracle (1)", "better fixed policy (0)", "face ceiling", "learner (95% band"] {
            assert!(svg.contains(name), "legend names {name}");
        }
        // One translucent band per subject: the interval over seeds.
        assert_eq!(svg.matches("<polygon").count(), results.subjects.len(), "{svg:.400}");
        assert!(svg.contains("opacity=\"0.2\""), "the band is translucent");
        assert!(is_png(&dir.path().join("curves.png")));
    }

    #[test]
    fn the_score_against_auc_has_a_point_and_an_interval_per_scored_subject() {
        let dir = tempfile::tempdir().expect("tempdir");
        let results = demo_results();
        let svg = write_plot(&ScoreVsAuc(&results), dir.path(), "score").expect("plot");
        for s in results.subjects.iter().filter(|s| s.normalised_score.is_some()) {
            assert!(svg.contains(&s.name), "{} is labelled", s.name);
        }
        assert!(is_png(&dir.path().join("score.png")));
    }

    #[test]
    fn a_cross_subject_map_writes_every_cell_and_a_colour_scale() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cell = |train: &str, test: &str, mean: f64, score: Option<f64>| Cell {
            train: vec![train.into()],
            test: test.into(),
            mean,
            ci95: 1.0,
            interval: None,
            trial_rewards: vec![mean],
            normalised_score: score,
            normalised_score_ci95: None,
            human_window_fraction: 0.5,
            decides_like: None,
            learner_seeds: vec![1],
        };
        let job = JobReport {
            kind: crate::study::CrossSubjectKind::Matrix,
            gradient_steps: 10,
            evaluation_trials: 1,
            transitions: Default::default(),
            cells: vec![cell("s01", "s02", 123.0, Some(0.25)), cell("s02", "s01", -45.0, None)],
        };
        let svg = write_plot(&CrossSubjectMap(&job), dir.path(), "map").expect("plot");
        assert!(svg.contains("123 (0.25)") && svg.contains("-45 (no headroom)"), "{svg:.300}");
        assert!(svg.contains("score"), "the colour scale is labelled");
        assert!(is_png(&dir.path().join("map.png")));
    }
}
