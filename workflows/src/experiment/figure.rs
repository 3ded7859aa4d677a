//! The sample-efficiency figure: score against the number of winning demonstrations, a line per
//! method with its standard deviation as error bars, as the paper plots it, written as a PNG.

use std::path::Path;
use std::sync::Once;

use anyhow::{Result, anyhow};
use plotters::prelude::*;

use super::TargetResults;

/// Figure size, pixels.
const SIZE: (u32, u32) = (800, 500);

/// Writes `out/sample-efficiency-W.png` for each winners' preference with a sweep; returns
/// the files written.
pub fn write_sample_efficiency(out: &Path, targets: &[TargetResults]) -> Result<Vec<String>> {
    let mut written = Vec::new();
    for target in targets.iter().filter(|t| !t.sweep.is_empty()) {
        let name = format!("sample-efficiency-{}.png", target.roles.winners);
        let rgb = draw(target)?;
        crate::png_file::write_rgb(&out.join(&name), SIZE.0, SIZE.1, &rgb)?;
        written.push(name);
    }
    Ok(written)
}

/// The figure as RGB bytes.
fn draw(target: &TargetResults) -> Result<Vec<u8>> {
    register_font();
    let mut rgb = vec![255u8; (SIZE.0 * SIZE.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        let plot_error = |e: DrawingAreaErrorKind<_>| anyhow!("drawing the figure: {e}");
        let max_winners = target.sweep.iter().map(|p| p.winners).max().unwrap_or(1);
        let mut chart = ChartBuilder::on(&root)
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
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], color.stroke_width(2))
                });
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
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_error)?;
        root.present().map_err(plot_error)?;
    }
    Ok(rgb)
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
