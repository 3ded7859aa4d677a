//! Runs the expert over a few seeds of every task and prints scores and timing (no rendering
//! unless `--render`). `cargo run --release -p sim --example expert_probe -- [seeds] [filter]`.
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seeds: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(5);
    let filter = args.get(2).cloned().unwrap_or_default();
    let render = args.iter().any(|a| a == "--render");
    let verbose = args.iter().any(|a| a == "-v");
    let assets = sim::TaskLibrary::builtin();
    for task in assets.tasks() {
        if !task.key().contains(&filter) {
            continue;
        }
        let (mut sum, mut sim_s) = (0.0, 0.0);
        let start = Instant::now();
        for seed in 0..seeds {
            let out =
                sim::run_expert_episode(&task, seed, sim::SimOptions::default(), &mut |rig, _| {
                    if render {
                        for n in sim::CAMERA_NAMES {
                            std::hint::black_box(rig.render(n, 96, 96).unwrap());
                        }
                    }
                });
            sum += out.score.score;
            sim_s += out.duration_s;
            if verbose || out.score.score < 0.99 {
                println!(
                    "  {} seed {seed}: {:.3} {:?} {:.1}s {:?}",
                    task.key(),
                    out.score.score,
                    out.score.end,
                    out.duration_s,
                    out.grasp
                );
                if verbose {
                    for e in &out.score.events {
                        println!("     {e}");
                    }
                }
            }
        }
        let wall = start.elapsed().as_secs_f64();
        println!(
            "{}: mean {:.3} over {seeds}, {:.1} sim s/episode, {:.0}x realtime",
            task.key(),
            sum / seeds as f64,
            sim_s / seeds as f64,
            sim_s / wall
        );
    }
}
