//! `crease train` and `crease distill`: the arguments of [`workflows::train`], a progress bar
//! and a line per checkpoint.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use policy::Precision;
use policy::data::Outcome;
use policy::loss::{self, Method};
use policy::train::Progress;
use workflows::train::{LoserParts, TrainObserver, TrainRequest, train_dataset};

#[derive(Args, Clone, Debug)]
pub struct TrainArgs {
    /// Dataset directory (with its catalog).
    #[arg(long)]
    pub dataset: PathBuf,
    /// ddpm, dpo, rpo, kto, rko or rko-norw.
    #[arg(long, value_parser = |s: &str| Method::parse(s))]
    pub method: Method,
    /// The preference to train for, e.g. pref_1.
    #[arg(long)]
    pub pref: String,
    /// Only this garment's episodes (preference names repeat across garments).
    #[arg(long)]
    pub garment: Option<String>,
    /// Frozen reference checkpoint (preference methods); the policy starts from it unless
    /// --init says otherwise.
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Warm-start from this checkpoint (incremental retraining).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Preset for a policy trained from scratch: paper, lite or lite-lowdim.
    #[arg(long, default_value = "lite")]
    pub preset: String,
    /// Optimiser steps.
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Batch size (the paper's is 64).
    #[arg(long, default_value_t = loss::BATCH_SIZE)]
    pub batch: usize,
    /// Learning rate. Default: 1e-4 from scratch (Chi et al.), 3e-5 when fine-tuning (paper).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Loss temperature beta. Default: the paper's for the method.
    #[arg(long)]
    pub beta: Option<f64>,
    /// Weight of a DDPM term on the winners added to a preference loss: a guard against
    /// satisfying the preference by denoising everything worse (0: the paper's losses alone).
    #[arg(long, default_value_t = 0.0)]
    pub ddpm_weight: f64,
    /// Validate and checkpoint every this many steps.
    #[arg(long, default_value_t = 500)]
    pub eval_every: usize,
    /// Also keep the weights every this many steps as OUT/step-N, to evaluate each later
    /// (`crease eval --checkpoint OUT/step-N`): a score-against-steps curve.
    #[arg(long)]
    pub keep_every: Option<usize>,
    /// Output folder for the `best` and `last` checkpoints and checkpoints.json.
    #[arg(long, default_value = "checkpoints")]
    pub out: PathBuf,
    #[command(flatten)]
    pub run: RunArgs,
    /// Train only on these episodes (ids, as `crease dataset ls` prints them); default: every
    /// episode with a role for the preference.
    #[arg(long, num_args = 1..)]
    pub episodes: Vec<String>,
    /// Train losers whole, ignoring lose-from marks and takeover windows (as crease did before
    /// labels could say where an episode went wrong).
    #[arg(long)]
    pub whole_losers: bool,
    /// Seconds of the policy's own steps before each takeover that a losing rollout teaches
    /// as losers (where its label has no lose-from mark).
    #[arg(long, default_value_t = 2.0, conflicts_with = "whole_losers")]
    pub loser_window: f64,
    /// Clip the gradients' global norm to this each step (the reference preference codes use
    /// 1.0); default: no clipping.
    #[arg(long)]
    pub clip_grad_norm: Option<f64>,
    /// DPO and RPO: pair each winner with the loser nearest to it in state (of a batch's
    /// worth of random ones), as Diffusion-DPO's pairs share a prompt; default: random pairs.
    #[arg(long)]
    pub nearest_pairs: bool,
    /// DDPM only: fit the preference's losers (their marked parts, as --whole-losers and
    /// --loser-window say) instead of its winners: the model of the losers that
    /// `crease policy guide` steers a policy away from.
    #[arg(long)]
    pub fit_losers: bool,
}

/// `crease distill`: a student of a trained checkpoint (any method's) that samples a chunk in
/// a few network evaluations, trained to reach the chunks the teacher's DDIM sampler reaches
/// from the same noise, on the observations of the preference's winners.
#[derive(Args, Clone, Debug)]
pub struct DistillArgs {
    /// Dataset directory (with its catalog).
    #[arg(long)]
    pub dataset: PathBuf,
    /// The trained checkpoint to distil; the student starts from its weights.
    #[arg(long)]
    pub teacher: PathBuf,
    /// The preference whose winners' observations the student learns on, e.g. pref_1.
    #[arg(long)]
    pub pref: String,
    /// Only this garment's episodes.
    #[arg(long)]
    pub garment: Option<String>,
    /// Network evaluations per chunk of the student (1 to the teacher's DDIM steps).
    #[arg(long, default_value_t = 1)]
    pub student_steps: usize,
    /// Optimiser steps.
    #[arg(long, default_value_t = 4000)]
    pub steps: usize,
    /// Batch size; each sample also runs the teacher's whole sampler.
    #[arg(long, default_value_t = loss::BATCH_SIZE)]
    pub batch: usize,
    /// Learning rate. Default: 5e-4.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Validate and checkpoint every this many steps.
    #[arg(long, default_value_t = 500)]
    pub eval_every: usize,
    /// Output folder for the `best` and `last` checkpoints and checkpoints.json.
    #[arg(long, default_value = "checkpoints-distilled")]
    pub out: PathBuf,
    #[command(flatten)]
    pub run: RunArgs,
}

/// How any run goes, whatever it trains.
#[derive(Args, Clone, Debug)]
pub struct RunArgs {
    /// Continue from OUT/last (weights, EMA, optimiser, data split).
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Number format of training: f32, or bf16 (mixed precision: bf16 activations over the
    /// f32 weights; faster for the paper preset on CPUs with bf16 units). A student's teacher
    /// samples in f32 either way.
    #[arg(long, default_value = "f32", value_parser = parse_training_precision)]
    pub precision: Precision,
}

impl DistillArgs {
    /// The run these arguments ask for.
    pub fn request(&self) -> TrainRequest {
        TrainRequest {
            dataset: self.dataset.clone(),
            method: Method::Distill,
            pref: self.pref.clone(),
            garment: self.garment.clone(),
            episodes: None,
            reference: Some(self.teacher.clone()),
            init: None,
            preset: String::new(),
            steps: self.steps,
            batch: self.batch,
            lr: self.lr,
            beta: None,
            ddpm_weight: 0.0,
            eval_every: self.eval_every,
            keep_every: None,
            out: self.out.clone(),
            resume: self.run.resume,
            seed: self.run.seed,
            precision: self.run.precision,
            losers: LoserParts::Whole,
            clip_grad_norm: None,
            nearest_pairs: false,
            distilled_steps: Some(self.student_steps),
            fit: Outcome::Win,
        }
    }
}

/// Parses `f32` or `bf16`; int8 is an inference format.
fn parse_training_precision(text: &str) -> Result<Precision, String> {
    match Precision::parse(text).map_err(|e| e.to_string())? {
        Precision::Int8 => Err("`int8` is an inference format: train in f32 or bf16".into()),
        precision => Ok(precision),
    }
}

impl TrainArgs {
    /// The run these arguments ask for.
    pub fn request(&self) -> TrainRequest {
        TrainRequest {
            dataset: self.dataset.clone(),
            method: self.method,
            pref: self.pref.clone(),
            garment: self.garment.clone(),
            episodes: (!self.episodes.is_empty()).then(|| self.episodes.clone()),
            reference: self.reference.clone(),
            init: self.init.clone(),
            preset: self.preset.clone(),
            steps: self.steps,
            batch: self.batch,
            lr: self.lr,
            beta: self.beta,
            ddpm_weight: self.ddpm_weight,
            eval_every: self.eval_every,
            keep_every: self.keep_every,
            out: self.out.clone(),
            resume: self.run.resume,
            seed: self.run.seed,
            precision: self.run.precision,
            clip_grad_norm: self.clip_grad_norm,
            nearest_pairs: self.nearest_pairs,
            distilled_steps: None,
            fit: match self.fit_losers {
                true => Outcome::Lose,
                false => Outcome::Win,
            },
            losers: match self.whole_losers {
                true => LoserParts::Whole,
                false => LoserParts::Marked {
                    window_s: self.loser_window,
                },
            },
        }
    }
}

/// The terminal's view of a run: a decoding bar, then a step bar with the losses, and a line
/// per phase and per checkpoint.
struct TerminalObserver {
    bar: ProgressBar,
    decoding: Option<ProgressBar>,
    method: Method,
    eval_every: usize,
}

impl TrainObserver for TerminalObserver {
    fn phase(&mut self, line: &str) {
        self.bar.suspend(|| eprintln!("{line}"));
    }

    fn decoding(&mut self, done: usize, total: usize) {
        let bar = self.decoding.get_or_insert_with(|| {
            ProgressBar::new(total as u64).with_style(
                ProgressStyle::with_template("decoding {bar:30} {pos}/{len} episodes")
                    .expect("a valid template"),
            )
        });
        bar.set_position(done as u64);
        if done == total {
            bar.finish_and_clear();
        }
    }

    fn step(&mut self, p: &Progress) {
        let bar = &self.bar;
        if bar.is_hidden() {
            // Drawn from the first step on, after the decoding bar has gone.
            bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
        }
        bar.set_position(p.step as u64);
        let validation = p.validation.map_or("-".into(), |v| format!("{v:.4}"));
        bar.set_message(match self.method {
            Method::Ddpm => format!(
                "{:.2} steps/s loss {:.4} val loss {validation}",
                p.steps_per_s, p.loss
            ),
            Method::Distill => format!(
                "{:.2} steps/s loss {:.4} val distance {validation}",
                p.steps_per_s, p.loss
            ),
            _ => format!(
                "{:.2} steps/s loss {:.4} margin {:+.4} acc {:.2} val margin {validation}",
                p.steps_per_s, p.loss, p.reward_margin, p.implicit_accuracy
            ),
        });
        // A line per checkpoint, so a log (or a terminal scrolled back) keeps the curve.
        if p.step.is_multiple_of(self.eval_every) || p.step == p.total {
            let action_mse = p
                .action_mse
                .map_or(String::new(), |m| format!(" val action mse {m:.4}"));
            // (`suspend` holds the bar's lock: read the message before.)
            let line = format!("step {}: {}{action_mse}", p.step, bar.message());
            bar.suspend(|| eprintln!("{line}"));
        }
    }
}

/// `crease train`: [`train_dataset`] with a progress bar, a line per checkpoint and a summary.
pub fn run(args: TrainArgs) -> Result<()> {
    run_request(&args.request())
}

/// `crease distill`: [`train_dataset`] of a student, shown as `crease train` shows a run.
pub fn distill(args: DistillArgs) -> Result<()> {
    run_request(&args.request())
}

fn run_request(request: &TrainRequest) -> Result<()> {
    let started = Instant::now();
    let bar = ProgressBar::new(request.steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}",
        )
        .expect("a valid template"),
    );
    bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    let mut observer = TerminalObserver {
        bar,
        decoding: None,
        method: request.method,
        eval_every: request.eval_every.max(1),
    };
    let summary = train_dataset(request, None, &mut observer)?;
    observer.bar.finish();
    let selected_by = match request.method {
        Method::Ddpm => "held-out action error",
        Method::Distill => "held-out distance from the teacher's chunks",
        _ => "held-out reward margin",
    };
    eprintln!(
        "trained {} steps in {:.0} s; best {} ({}), last {}",
        summary.steps,
        started.elapsed().as_secs_f64(),
        summary.best.display(),
        summary
            .best_metric
            .map_or("no validation data".into(), |m| {
                format!("{selected_by} {m:.4}")
            }),
        summary.last.display()
    );
    Ok(())
}
