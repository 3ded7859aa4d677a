//! `crease experiment PLAN.toml --out DIR`: the arguments of [`workflows::experiment`], a bar
//! per stage, and where the report is.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use workflows::experiment::{
    ExperimentObserver, ExperimentRequest, Plan, Scale, report_path, run_experiment,
};

#[derive(Args)]
pub struct ExperimentArgs {
    /// The plan file (TOML): garment, preferences, scale, methods; see assets/experiments/.
    plan: PathBuf,
    /// The experiment folder; an existing one is continued where it stopped.
    #[arg(long)]
    out: PathBuf,
    /// Run at this scale instead of the plan's (smoke, cpu or paper).
    #[arg(long, value_parser = parse_scale)]
    scale: Option<Scale>,
    /// Folder with garment files. Default: $CREASE_ASSETS, else ./assets, else built in.
    #[arg(long)]
    assets: Option<PathBuf>,
}

fn parse_scale(text: &str) -> Result<Scale, String> {
    Scale::parse(text).map_err(|e| e.to_string())
}

/// `crease experiment`: checks the plan, runs or continues it, prints where the report is.
pub fn run(args: ExperimentArgs) -> Result<()> {
    let mut plan = Plan::read(&args.plan)?;
    if let Some(scale) = args.scale {
        plan.scale = scale;
    }
    let library = sim::TaskLibrary::load(args.assets.as_deref()).context("loading the garments")?;
    let preferences: Vec<String> = (library.garment(&plan.garment)?.preferences.iter())
        .map(|p| p.name.clone())
        .collect();
    let checked = plan
        .check(&preferences)
        .with_context(|| format!("{}", args.plan.display()))?;
    let request = ExperimentRequest {
        plan: checked,
        out: args.out.clone(),
        assets: args.assets,
    };
    let results = run_experiment(&request, &mut StageBars::default())?;
    println!(
        "report: {} ({} tasks)",
        report_path(&args.out).display(),
        results.targets.len()
    );
    Ok(())
}

/// One bar for the running stage; a line for each stage that ends.
#[derive(Default)]
struct StageBars {
    bar: Option<ProgressBar>,
}

impl ExperimentObserver for StageBars {
    fn stage_started(&mut self, name: &str, done: usize, total: usize) {
        let bar = ProgressBar::new(total as u64).with_style(
            ProgressStyle::with_template(
                "{prefix:24} [{bar:30}] {pos}/{len} [{elapsed_precise} < {eta_precise}]",
            )
            .expect("a valid template")
            .progress_chars("=> "),
        );
        bar.set_prefix(name.to_string());
        bar.set_position(done as u64);
        self.bar = Some(bar);
    }

    fn stage_progress(&mut self, _name: &str, done: usize, total: usize) {
        if let Some(bar) = &self.bar {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        }
    }

    fn stage_finished(&mut self, name: &str, seconds: f64, kept: bool) {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
        }
        match kept {
            true => println!("{name}: kept from an earlier run ({seconds:.1} s then)"),
            false => println!("{name}: done in {seconds:.1} s"),
        }
    }

    fn line(&mut self, line: &str) {
        match &self.bar {
            Some(bar) => bar.suspend(|| eprintln!("{line}")),
            None => eprintln!("{line}"),
        }
    }
}
