//! The teleop benchmark behind `crease teleop bench`: the stand-in headset sends frames over
//! loopback to the endpoint at a given rate while a real-time control loop runs a chunked
//! policy with headset takeover on an ideal rig. The headset's script engages and releases the
//! grip over and over, so every figure covers many takeovers and re-engages.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::calibration::Calibration;
use crate::clutch::{Clutch, ClutchConfig};
use crate::control::{ControlLoop, LoopConfig, TickSummary};
use crate::kinematic::KinematicRig;
use crate::operator::QuestOperator;
use crate::quest::headset::Keyframe;
use crate::quest::{EndpointConfig, HeadsetOptions, HeadsetScript, QuestEndpoint, StandInHeadset};
use rig::ControlSource;

use crate::takeover::TakeoverEvent;
use crate::waypoints::WaypointPolicy;
use rig::{ArmSide, Robot};

/// Figures for one frame rate.
#[derive(Debug, Clone, Serialize)]
pub struct BenchRun {
    /// Frames per second the headset was asked to send on each topic.
    pub rate_hz: f64,
    pub duration_s: f64,
    /// Frames the endpoint received per second (poses, inputs, twists, keepalives).
    pub frames_per_s: f64,
    /// Pose frames received per second, both hands.
    pub pose_frames_per_s: f64,
    /// Frame taken off the socket -> filtered command handed to the rig, operator ticks.
    pub latency_us_p50: f64,
    pub latency_us_p99: f64,
    pub latency_us_max: f64,
    pub latency_samples: usize,
    /// Ticks from the engaging frame's arrival to the first operator tick, worst case.
    pub takeover_switch_ticks: u64,
    pub takeovers: usize,
    /// Largest filtered command step on an engage tick.
    pub engage_jump_m: f64,
    /// Largest step the clutch asked for on an engage tick (before the filter).
    pub engage_proposal_jump_m: f64,
    /// One tick at the arm's velocity limit, for comparison with `engage_jump_m`.
    pub velocity_limit_step_m: f64,
    /// Haptic frames the headset received (a pulse and its stop per takeover).
    pub haptic_frames: u64,
}

/// The whole benchmark: worst figures over the runs, then each run.
#[derive(Debug, Clone, Serialize)]
pub struct BenchReport {
    pub latency_us_p50: f64,
    pub latency_us_p99: f64,
    pub takeover_switch_ticks: u64,
    pub engage_jump_m: f64,
    pub frames_per_s: f64,
    pub runs: Vec<BenchRun>,
}

/// Runs the benchmark at each rate for `duration` each.
pub fn run(rates_hz: &[f64], duration: Duration) -> std::io::Result<BenchReport> {
    let runs = rates_hz
        .iter()
        .map(|&rate| run_one(rate, duration))
        .collect::<std::io::Result<Vec<_>>>()?;
    let worst = |f: fn(&BenchRun) -> f64| runs.iter().map(f).fold(0.0, f64::max);
    Ok(BenchReport {
        latency_us_p50: worst(|r| r.latency_us_p50),
        latency_us_p99: worst(|r| r.latency_us_p99),
        takeover_switch_ticks: runs
            .iter()
            .map(|r| r.takeover_switch_ticks)
            .max()
            .unwrap_or(0),
        engage_jump_m: worst(|r| r.engage_jump_m),
        frames_per_s: runs
            .iter()
            .map(|r| r.frames_per_s)
            .fold(f64::INFINITY, f64::min),
        runs,
    })
}

/// The headset's script: the right hand circles while the grip is pressed for 0.3 s and
/// released for 0.2 s, again and again.
pub fn engage_cycle_script(rate_hz: f64) -> HeadsetScript {
    let mut keys = Vec::new();
    let period = 0.5;
    for cycle in 0..2 {
        let t0 = cycle as f64 * period;
        for (dt, grip) in [(0.0, 1.0), (0.3, 0.0)] {
            let t = t0 + dt;
            let angle = t / (2.0 * period) * std::f64::consts::TAU;
            keys.push(Keyframe {
                t,
                hand: ArmSide::Right,
                position: [0.1 * angle.cos(), 1.0, 0.1 * angle.sin()],
                orientation: [0.0, 0.0, 0.0, 1.0],
                grip,
                trigger: 0.0,
                upper: false,
                lower: false,
            });
        }
    }
    keys.push(Keyframe {
        t: 2.0 * period,
        grip: 0.0,
        position: [0.1, 1.0, 0.0],
        ..keys[0]
    });
    HeadsetScript {
        rate_hz,
        repeat: true,
        keys,
    }
}

fn run_one(rate_hz: f64, duration: Duration) -> std::io::Result<BenchRun> {
    let endpoint = QuestEndpoint::start(EndpointConfig {
        listen: "127.0.0.1:0".parse().expect("literal address"),
        ..EndpointConfig::default()
    })?;
    let rig = KinematicRig::tabletop();
    let limits = rig.description().arms.right.limits;
    let config = LoopConfig::default();
    let operator = QuestOperator::new(
        endpoint.headset(),
        Clutch::new(ClutchConfig::default(), Calibration::default()),
        Some(endpoint.haptics()),
    );
    let policy = WaypointPolicy::new(
        ArmSide::Right,
        vec![[0.3, 0.2, 0.15], [0.1, -0.2, 0.2]],
        0.004,
        16,
    );
    let control = ControlLoop::new(rig, config)
        .with_operator(Box::new(operator))
        .with_policy(Box::new(policy));

    let ticks: Arc<Mutex<Vec<TickSummary>>> = Arc::default();
    let seen = ticks.clone();
    let loop_thread = control.spawn(move |summary, _| {
        seen.lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(summary.clone());
        true
    })?;
    let headset = StandInHeadset::spawn(
        HeadsetOptions {
            max_duration: Some(duration),
            ..HeadsetOptions::new(endpoint.local_addr().to_string())
        },
        engage_cycle_script(rate_hz),
    )?;
    let started = Instant::now();
    let frames_before = endpoint.status().frames_received;
    let report = headset.join();
    let elapsed = started.elapsed().as_secs_f64();
    let frames = endpoint.status().frames_received - frames_before;
    let (_, result) = loop_thread.stop();
    result.map_err(std::io::Error::other)?;
    let ticks = std::mem::take(&mut *ticks.lock().unwrap_or_else(|e| e.into_inner()));

    let mut latencies: Vec<f64> = ticks
        .iter()
        .filter(|t| t.controller == ControlSource::Operator)
        .filter_map(|t| t.latency())
        .map(|d| d.as_secs_f64() * 1e6)
        .collect();
    latencies.sort_by(f64::total_cmp);
    let mut switch_ticks = 0;
    let mut engage_jump: f64 = 0.0;
    let mut proposal_jump: f64 = 0.0;
    let mut takeovers = 0;
    for (i, tick) in ticks.iter().enumerate() {
        if !matches!(tick.event, Some(TakeoverEvent::Started(_))) {
            continue;
        }
        takeovers += 1;
        engage_jump = engage_jump.max(tick.command_step_m());
        proposal_jump = proposal_jump.max(tick.proposal_step_m().unwrap_or(0.0));
        // Ticks that started after the engaging frame arrived, up to and including this one.
        if let Some(arrived) = tick.input_received_at {
            let waited = ticks[..i]
                .iter()
                .rev()
                .take_while(|t| t.started_at >= arrived)
                .count() as u64;
            switch_ticks = switch_ticks.max(waited + 1);
        }
    }
    Ok(BenchRun {
        rate_hz,
        duration_s: elapsed,
        frames_per_s: frames as f64 / elapsed,
        pose_frames_per_s: report.pose_frames as f64 / elapsed,
        latency_us_p50: percentile(&latencies, 0.50),
        latency_us_p99: percentile(&latencies, 0.99),
        latency_us_max: latencies.last().copied().unwrap_or(0.0),
        latency_samples: latencies.len(),
        takeover_switch_ticks: switch_ticks,
        takeovers,
        engage_jump_m: engage_jump,
        engage_proposal_jump_m: proposal_jump,
        velocity_limit_step_m: limits.max_speed / config.rate_hz,
        haptic_frames: report.haptic_frames,
    })
}

/// The `q` quantile of sorted samples (nearest rank); 0 when there are none.
fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_the_nearest_rank() {
        let samples: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&samples, 0.5), 50.0);
        assert_eq!(percentile(&samples, 0.99), 99.0);
        assert_eq!(percentile(&[], 0.5), 0.0);
    }

    #[test]
    fn a_short_bench_measures_takeovers_latency_and_no_engage_jump() {
        let report = run(&[200.0], Duration::from_millis(1200)).unwrap();
        let run = &report.runs[0];
        assert!(run.takeovers >= 2, "{run:?}");
        assert!(run.latency_samples > 50, "{run:?}");
        assert_eq!(
            run.engage_proposal_jump_m, 0.0,
            "clutch re-anchors: {run:?}"
        );
        assert!(run.engage_jump_m <= run.velocity_limit_step_m + 1e-12);
        assert!(
            run.haptic_frames >= 2,
            "takeover pulses reach the headset: {run:?}"
        );
        assert!(run.frames_per_s > 200.0, "{run:?}");
    }
}
