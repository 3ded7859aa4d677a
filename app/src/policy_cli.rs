//! `crease policy ...`: the policy presets with their parameter counts, the benchmark, and a
//! policy served to a rig on another machine.

use anyhow::Result;
use clap::{Args, Subcommand};
use policy::bench::{self, BenchOptions};
use policy::config::PRESET_NAMES;
use policy::normalizer::{MinMaxNormalizer, Normalizers};
use policy::tch::Device;
use policy::{DiffusionPolicy, PolicyConfig};

#[derive(Subcommand)]
pub enum PolicyCommand {
    /// Print every preset (as data) with its parameter counts.
    Presets {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Measure inference latency (one chunk, batch 1, observation encoding included) and
    /// training throughput (DDPM, and RKO with its frozen reference).
    Bench(BenchArgs),
    /// Write a checkpoint that samples a policy guided away from a model of its preference's
    /// losers: each DDIM step predicts (1 + weight) x the policy's output minus weight x the
    /// losers model's. Fit that model with `crease train --method ddpm --fit-losers` from the
    /// policy's start.
    Guide {
        /// The policy to guide.
        #[arg(long)]
        policy: std::path::PathBuf,
        /// The model of the same preference's losers, from the same start.
        #[arg(long)]
        losers: std::path::PathBuf,
        /// Guidance weight (0: the policy alone).
        #[arg(long, default_value_t = workflows::guide::DEFAULT_WEIGHT)]
        weight: f64,
        /// Folder of the guided checkpoint.
        #[arg(long)]
        out: std::path::PathBuf,
    },
    /// Serve a checkpoint over TCP to `crease rollout --policy HOST:PORT` on the machine at the
    /// rig (this one, e.g., has the GPU). Runs until stopped.
    Serve {
        /// Checkpoint directory (crease's, or a LeRobot `pretrained_model/`).
        #[arg(long)]
        checkpoint: std::path::PathBuf,
        /// Where to listen.
        #[arg(long, default_value = "0.0.0.0:15040")]
        listen: std::net::SocketAddr,
        /// Number format of inference: f32, bf16 or int8 (see `crease eval --help`).
        #[arg(long, default_value = "f32", value_parser = policy::Precision::parse)]
        precision: policy::Precision,
    },
}

#[derive(Args)]
pub struct BenchArgs {
    /// paper, lite or lite-lowdim.
    #[arg(long, default_value = "paper")]
    preset: String,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    /// Timed inference calls.
    #[arg(long, default_value_t = 20)]
    iterations: usize,
    /// Timed training steps per method.
    #[arg(long, default_value_t = 7)]
    train_steps: usize,
    /// Training batch size.
    #[arg(long, default_value_t = 8)]
    train_batch: usize,
    /// DDIM steps per chunk.
    #[arg(long, default_value_t = 10)]
    ddim_steps: usize,
    /// Network evaluations per chunk of the distilled students timed beside DDIM (none: `--student-steps`
    /// with no value).
    #[arg(long, num_args = 0.., value_delimiter = ',', default_values_t = [1, 2, 3])]
    student_steps: Vec<usize>,
    /// Torch CPU threads. Default: the number of cores.
    #[arg(long)]
    threads: Option<i32>,
}

pub fn run(command: PolicyCommand) -> Result<()> {
    match command {
        PolicyCommand::Presets { json } => presets(json),
        PolicyCommand::Bench(args) => run_bench(args),
        PolicyCommand::Serve {
            checkpoint,
            listen,
            precision,
        } => serve(&checkpoint, listen, precision),
        PolicyCommand::Guide {
            policy,
            losers,
            weight,
            out,
        } => workflows::guide::guide(&workflows::guide::GuideRequest {
            policy,
            losers,
            weight,
            out,
        }),
    }
}

fn serve(
    checkpoint: &std::path::Path,
    listen: std::net::SocketAddr,
    precision: policy::Precision,
) -> Result<()> {
    use anyhow::Context;
    let device = policy::device::select_device();
    let (mut loaded, _) = policy::checkpoint::load(checkpoint, device)
        .with_context(|| format!("loading {}", checkpoint.display()))?;
    loaded.prepare_for_inference(precision);
    let listener =
        std::net::TcpListener::bind(listen).with_context(|| format!("listening on {listen}"))?;
    eprintln!(
        "serving {} ({precision}, {device:?}) on {}",
        checkpoint.display(),
        listener.local_addr()?
    );
    policy::remote::serve(listener, loaded, checkpoint.display().to_string())
}

fn presets(json: bool) -> Result<()> {
    let mut all = Vec::new();
    for name in PRESET_NAMES {
        let config = PolicyConfig::preset(name)?;
        let unit = |d: usize| {
            let (lo, hi) = (vec![-1.0; d], vec![1.0; d]);
            MinMaxNormalizer::fit([lo.as_slice(), hi.as_slice()]).map_err(anyhow::Error::from)
        };
        let normalizers = Normalizers {
            state: unit(config.state_dim())?,
            action: unit(config.action_dim)?,
            images: Vec::new(),
        };
        let counts = DiffusionPolicy::new(config.clone(), normalizers, Device::Cpu)?.param_counts();
        all.push(serde_json::json!({ "config": config, "params": counts }));
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&all)?);
    } else {
        for entry in &all {
            println!("{}\n", serde_json::to_string_pretty(entry)?);
        }
    }
    Ok(())
}

fn run_bench(args: BenchArgs) -> Result<()> {
    let device = policy::device::select_device();
    if let Some(threads) = args.threads {
        policy::tch::set_num_threads(threads.max(1));
    }
    let mut config = PolicyConfig::preset(&args.preset)?;
    config.diffusion.inference_steps = args.ddim_steps;
    config.validate()?;
    for &steps in &args.student_steps {
        let mut student = config.clone();
        student.diffusion.distilled_steps = Some(steps);
        student.validate()?;
    }
    let options = BenchOptions {
        infer_iterations: args.iterations.max(1),
        train_steps: args.train_steps.max(1),
        train_batch: args.train_batch.max(2),
        student_steps: args.student_steps.clone(),
    };
    if !args.json {
        eprintln!(
            "benchmarking preset {} on {}",
            config.preset,
            policy::device::describe(device)
        );
    }
    let report = bench::run(&config, device, &options)?;
    if args.json {
        println!("{}", crate::bench_output::json(&report)?);
    } else {
        println!(
            "parameters: {} total, {} U-Net, {} encoders",
            report.params_total, report.params_unet, report.params_encoders
        );
        println!(
            "inference: {:.1} ms median, {:.1} ms p95 per chunk ({} DDIM steps)",
            report.infer_ms_median, report.infer_ms_p95, report.ddim_steps
        );
        let reduced = [
            (
                "bf16",
                report.infer_ms_median_bf16,
                report.infer_ms_p95_bf16,
                report.bf16_chunk_max_abs_diff,
            ),
            (
                "int8",
                report.infer_ms_median_int8,
                report.infer_ms_p95_int8,
                report.int8_chunk_max_abs_diff,
            ),
        ];
        for (format, median, p95, diff) in reduced {
            println!(
                "inference in {format}: {median:.1} ms median, {p95:.1} ms p95; chunk within {diff:.4} of f32"
            );
        }
        for student in &report.students {
            println!(
                "distilled student of {} steps: {:.1} ms median f32, {:.1} ms bf16, {:.1} ms int8",
                student.steps,
                student.infer_ms_median,
                student.infer_ms_median_bf16,
                student.infer_ms_median_int8
            );
        }
        println!(
            "training at batch {}: {:.2} samples/s DDPM, {:.2} samples/s RKO",
            report.train_batch, report.train_samples_per_s, report.train_samples_per_s_rko
        );
        println!("device: {}", report.device);
        println!("{}", crate::bench_output::profile_line());
    }
    Ok(())
}
