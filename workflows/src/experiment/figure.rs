//! The experiment's figures, written as PNGs: sample efficiency (score against the number of
//! winning demonstrations, a line per method with its standard deviation as error bars, as the
//! paper plots it), the variants' score against training steps beside their held-out margin,
//! and the improvement loop (score against rounds and against interventions).

use std::path::Path;
use std::sync::Once;

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use super::{LoopResults, TargetResults, VariantRun};

/// Figure size, pixels.
const SIZE: (u32, u32) = (800, 500);

/// Writes `out/sample-efficiency-W.png` for each winners' preference with a sweep; returns
/// the files written.
pub fn write_sample_efficiency(out: &Path, targets: &[TargetResults]) -> Result<Vec<String>> {
    let mut written = Vec::new();
    for target in targets.iter().filter(|t| !t.sweep.is_empty()) {
        let name = format!("sample-efficiency-{}.png", target.roles.winners);
        write_figure(out, &name, |root| draw(root, target))?;
        written.push(name);
    }
    Ok(written)
}

/// The sample-efficiency figure.
fn draw(root: &Canvas<'_>, target: &TargetResults) -> Result<()> {
    let plot_error = |e: DrawingAreaErrorKind<_>| anyhow!("drawing the figure: {e}");
    let max_winners = target.sweep.iter().map(|p| p.winners).max().unwrap_or(1);
    let mut chart = ChartBuilder::on(root)
        .caption(
            format!(
                "{}: score against winning demonstrations",
                target.roles.winners
            ),
            ("sans-serif", 22),
        )
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..(max_winners as f64 * 1.08), 0f64..1.05)
        .map_err(plot_error)?;
    chart
        .configure_mesh()
        .x_desc("winning demonstrations")
        .y_desc("step-wise score")
        .draw()
        .map_err(plot_error)?;
    let mut methods: Vec<_> = target.sweep.iter().map(|p| p.method).collect();
    methods.dedup();
    for (k, method) in methods.into_iter().enumerate() {
        let color = Palette99::pick(k).to_rgba();
        let points: Vec<(f64, f64, f64)> = (target.sweep.iter())
            .filter(|p| p.method == method)
            .map(|p| {
                let r = &p.evaluated.evaluation;
                (p.winners as f64, r.score_mean, r.score_std)
            })
            .collect();
        chart
            .draw_series(LineSeries::new(
                points.iter().map(|&(x, y, _)| (x, y)),
                color.stroke_width(2),
            ))
            .map_err(plot_error)?
            .label(method.name())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2)));
        chart
            .draw_series(points.iter().map(|&(x, y, std)| {
                ErrorBar::new_vertical(
                    x,
                    (y - std).max(0.0),
                    y,
                    (y + std).min(1.0),
                    color.filled(),
                    8,
                )
            }))
            .map_err(plot_error)?;
    }
    draw_legend(&mut chart)
}

/// Writes `out/score-steps-W.png` for each winners' preference whose variants scored their
/// weights during training; returns the files written.
pub fn write_score_curves(out: &Path, targets: &[TargetResults]) -> Result<Vec<String>> {
    let mut written = Vec::new();
    for target in targets {
        let runs: Vec<&VariantRun> = target
            .variants
            .iter()
            .filter(|r| !r.curve.is_empty())
            .collect();
        if runs.is_empty() {
            continue;
        }
        let name = format!("score-steps-{}.png", target.roles.winners);
        let title = format!(
            "{}: score and held-out margin against training steps",
            target.roles.winners
        );
        write_figure(out, &name, |root| draw_score_curves(root, &title, &runs))?;
        written.push(name);
    }
    Ok(written)
}

/// Two panels, a line per run: the simulator score of the weights at each kept step, and their
/// held-out reward margin (a preference loss's own measure of progress).
fn draw_score_curves(root: &Canvas<'_>, title: &str, runs: &[&VariantRun]) -> Result<()> {
    let plot_error = |e: DrawingAreaErrorKind<_>| anyhow!("drawing the figure: {e}");
    let titled = root.titled(title, ("sans-serif", 22)).map_err(plot_error)?;
    let (left, right) = titled.split_horizontally(SIZE.0 / 2);
    let series = |value: fn(&super::CurvePoint) -> Option<f64>| -> Vec<Vec<(f64, f64)>> {
        (runs.iter())
            .map(|run| {
                (run.curve.iter())
                    .filter_map(|p| value(p).map(|v| (p.step as f64, v)))
                    .collect()
            })
            .collect()
    };
    let scores = series(|p| Some(p.evaluation.score_mean));
    let margins = series(|p| p.held_out.reward_margin);
    let max_step = runs
        .iter()
        .flat_map(|r| r.curve.last())
        .map(|p| p.step)
        .max()
        .unwrap_or(1);
    let x_range = 0f64..max_step as f64 * 1.05;
    let margin_range = {
        let values = margins.iter().flatten().map(|p| p.1);
        let (low, high) = values.fold((0f64, 0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
        (low - 0.1)..(high + 0.1)
    };
    let panels = [
        (left, "step-wise score", x_range.clone(), 0f64..1.05, scores),
        (
            right,
            "held-out reward margin",
            x_range,
            margin_range,
            margins,
        ),
    ];
    for (area, label, x, y, lines) in panels {
        let mut chart = ChartBuilder::on(&area)
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(x, y)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .x_labels(5)
            .x_label_formatter(&|step| format!("{step:.0}"))
            .x_desc("training step")
            .y_desc(label)
            .draw()
            .map_err(plot_error)?;
        for (k, (run, line)) in runs.iter().zip(lines).enumerate() {
            let color = Palette99::pick(k).to_rgba();
            chart
                .draw_series(LineSeries::new(line, color.stroke_width(2)))
                .map_err(plot_error)?
                .label(format!("{} {}", run.method.name(), run.variant))
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        draw_legend(&mut chart)?;
    }
    Ok(())
}

/// Writes `out/loop-W-METHOD.png`; returns its name.
pub fn write_loop(out: &Path, results: &LoopResults) -> Result<String> {
    let l = &results.settings;
    let name = format!("loop-{}-{}.png", l.preference, l.method.name());
    write_figure(out, &name, |root| draw_loop(root, results))?;
    Ok(name)
}

/// Two panels: the held-out score of each round's policy against the round, and against the
/// interventions made so far; a line per seed (with its std as error bars) and, with several
/// seeds, their mean.
fn draw_loop(root: &Canvas<'_>, results: &LoopResults) -> Result<()> {
    let plot_error = |e: DrawingAreaErrorKind<_>| anyhow!("drawing the figure: {e}");
    let l = &results.settings;
    let titled = root
        .titled(
            &format!(
                "{}: the loop with {}, score of each round's policy",
                l.preference,
                l.method.name()
            ),
            ("sans-serif", 22),
        )
        .map_err(plot_error)?;
    let (left, right) = titled.split_horizontally(SIZE.0 / 2);
    let pooled = results.pooled();
    for (area, label, by_interventions) in [
        (left, "round", false),
        (right, "interventions so far", true),
    ] {
        let x = |round: usize, so_far: f64| match by_interventions {
            true => so_far,
            false => round as f64,
        };
        let max_x = (results.runs.iter())
            .flat_map(|run| (0..run.rounds.len()).map(|k| x(k, run.interventions_to(k) as f64)))
            .fold(1.0, f64::max);
        let mut chart = ChartBuilder::on(&area)
            .margin(16)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(-0.05 * max_x..max_x * 1.08, 0f64..1.05)
            .map_err(plot_error)?;
        chart
            .configure_mesh()
            .x_labels(pooled.len().max(2))
            .x_desc(label)
            .y_desc("step-wise score")
            .draw()
            .map_err(plot_error)?;
        for (k, run) in results.runs.iter().enumerate() {
            let series: Vec<(f64, f64, f64)> = (run.rounds.iter().enumerate())
                .map(|(n, round)| {
                    let r = &round.evaluated.evaluation;
                    (
                        x(n, run.interventions_to(n) as f64),
                        r.score_mean,
                        r.score_std,
                    )
                })
                .collect();
            let color = Palette99::pick(k).to_rgba();
            chart
                .draw_series(LineSeries::new(
                    series.iter().map(|&(x, y, _)| (x, y)),
                    color.stroke_width(2),
                ))
                .map_err(plot_error)?
                .label(format!("seed {}", run.seed))
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color));
            chart
                .draw_series(series.iter().map(|&(x, y, std)| {
                    let (low, high) = ((y - std).max(0.0), (y + std).min(1.0));
                    ErrorBar::new_vertical(x, low, y, high, color.filled(), 8)
                }))
                .map_err(plot_error)?;
        }
        if results.runs.len() > 1 {
            let mean = pooled
                .iter()
                .map(|p| (x(p.round, p.interventions_so_far), p.score));
            chart
                .draw_series(LineSeries::new(mean, BLACK.stroke_width(4)))
                .map_err(plot_error)?
                .label("mean")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], BLACK));
            draw_legend(&mut chart)?;
        }
    }
    Ok(())
}

/// What the figures draw on.
type Canvas<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// A chart of the figures: numbers against numbers.
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The series' names in a box over the chart.
fn draw_legend<'a>(chart: &mut Chart<'a, 'a>) -> Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow!("drawing the figure's legend: {e}"))
}

/// Draws a figure on a white canvas of [`SIZE`] and writes it as the PNG `out/name`.
fn write_figure(
    out: &Path,
    name: &str,
    draw: impl FnOnce(&Canvas<'_>) -> Result<()>,
) -> Result<()> {
    register_font();
    let mut rgb = vec![255u8; (SIZE.0 * SIZE.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        draw(&root)?;
        root.present().map_err(|e| anyhow!("drawing {name}: {e}"))?;
    }
    crate::png_file::write_rgb(&out.join(name), SIZE.0, SIZE.1, &rgb)
}

/// plotters draws text with a font it is given: egui's own, already in the binary.
fn register_font() {
    static REGISTER: Once = Once::new();
    REGISTER.call_once(|| {
        // The font is a valid TrueType file compiled into epaint_default_fonts.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            epaint_default_fonts::UBUNTU_LIGHT,
        );
    });
}
