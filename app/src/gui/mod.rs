//! The crease window: one place for demonstrators (Record), operators (Operate, Retrain) and
//! annotators (Annotate). `crease` with no subcommand opens it on the simulated rig.
//!
//! Nothing heavy runs on the GUI thread: the [`service::RigService`] thread runs the control loop,
//! renders the cameras and writes recordings; training, evaluation and checkpoint loading run on
//! worker threads; the window reads their newest state each frame and uploads a camera texture
//! only when a new frame arrived.

mod annotate;
mod app;
mod keys;
mod operate;
mod record;
mod retrain;
mod service;
mod settings;
#[cfg(test)]
mod tests;
mod views;

use std::path::PathBuf;

use anyhow::anyhow;

use drivers::RigSpec;

pub use app::CreaseApp;

/// `crease gui`: how to open the window.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct GuiArgs {
    /// The rig to open: `sim:GARMENT/PREFERENCE` (e.g. `sim:tshirt/pref_1`, three cameras) or
    /// a rig file (`.toml`); the remembered one otherwise.
    #[arg(long)]
    pub rig: Option<RigSpec>,
    /// Dataset folder to record into and annotate (remembered from the last run otherwise).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Folder of trained checkpoints (with `checkpoints.json`) for the Operate and Retrain tabs.
    /// Default: `checkpoints/` inside the dataset.
    #[arg(long)]
    pub checkpoints: Option<PathBuf>,
    /// Tab to open: record, operate, annotate or retrain.
    #[arg(long)]
    pub tab: Option<String>,
    /// Print the window's measured frames per second, once a second, to stderr.
    #[arg(long)]
    pub log_fps: bool,
    /// Save a PNG of the window here once the cameras are live, then close (for docs/).
    #[arg(long)]
    pub screenshot: Option<PathBuf>,
    /// Seconds after opening before the screenshot (default 4: the layout has settled).
    #[arg(long, requires = "screenshot")]
    pub screenshot_delay: Option<f64>,
    /// The Rerun viewer *Stream to Rerun* and *Open in Rerun* send to (started there when none
    /// listens). Default: 127.0.0.1:9876.
    #[arg(long)]
    pub rerun: Option<std::net::SocketAddr>,
    /// Close the window after this many seconds (for measurements).
    #[arg(long)]
    pub exit_after: Option<f64>,
}

/// Opens the window and returns when it is closed.
pub fn run(args: GuiArgs) -> anyhow::Result<()> {
    // Training, evaluation and the policy share the machine with the window and the rig.
    policy::device::reserve_cores(1);
    let tab = match &args.tab {
        Some(name) => Some(settings::Tab::parse(name).ok_or_else(|| {
            anyhow!("--tab {name:?}: expected record, operate, annotate or retrain")
        })?),
        None => None,
    };
    let options = eframe::NativeOptions {
        viewport: eframe::egui::ViewportBuilder::default()
            .with_title("crease")
            .with_inner_size([1280.0, 800.0])
            .with_min_inner_size([900.0, 600.0]),
        renderer: eframe::Renderer::Glow,
        // A run that only takes a screenshot must not overwrite the user's remembered layout.
        persist_window: args.screenshot.is_none(),
        ..Default::default()
    };
    eframe::run_native(
        "crease",
        options,
        Box::new(move |cc| Ok(Box::new(CreaseApp::new(cc, args, tab)))),
    )
    .map_err(|e| anyhow!("cannot open the window: {e}. Is a display available (DISPLAY or WAYLAND_DISPLAY)? Under a headless session run it inside `xvfb-run`."))
}
