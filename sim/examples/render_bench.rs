//! Times the simulated cameras' rasteriser on the demo scene (a 1000-triangle cloth folded in
//! half, two grippers) and writes what each camera sees as PNG files.
//!
//! `cargo run -p sim --release --example render_bench [OUT_DIR]` (default `/tmp`) prints one JSON
//! object per camera and size: `{"camera":..,"width":..,"height":..,"frames":..,"us_per_frame":..}`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use sim::render::{CameraModel, DemoScene, Renderer};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out_dir = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "/tmp".into()));
    let demo = DemoScene::new(25, 20);
    let scene = demo.scene();
    let mut renderer = Renderer::new();
    for (size, frames) in [(96u32, 3000u32), (512, 100)] {
        let cameras = [
            ("birdseye", CameraModel::birds_eye(&demo.table, size, size)?),
            (
                "left_wrist",
                CameraModel::wrist(&demo.grippers[0].pose, size, size)?,
            ),
            (
                "right_wrist",
                CameraModel::wrist(&demo.grippers[1].pose, size, size)?,
            ),
        ];
        for (name, camera) in cameras {
            renderer.render(&scene, &camera)?;
            let start = Instant::now();
            for _ in 0..frames {
                std::hint::black_box(renderer.render(std::hint::black_box(&scene), &camera)?);
            }
            let us_per_frame = start.elapsed().as_secs_f64() * 1e6 / frames as f64;
            println!(
                "{{\"camera\":\"{name}\",\"width\":{size},\"height\":{size},\"triangles\":{},\"frames\":{frames},\"us_per_frame\":{us_per_frame:.1}}}",
                demo.triangles.len()
            );
            let path = out_dir.join(format!("crease_render_{name}_{size}.png"));
            write_png(&path, renderer.render(&scene, &camera)?, size, size)?;
        }
    }
    Ok(())
}

fn write_png(
    path: &Path,
    rgb: &[u8],
    width: u32,
    height: u32,
) -> Result<(), Box<dyn std::error::Error>> {
    let file = std::fs::File::create(path)
        .map_err(|e| format!("cannot create {}: {e}", path.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.write_header()?.write_image_data(rgb)?;
    Ok(())
}
