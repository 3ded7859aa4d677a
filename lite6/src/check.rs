//! A read-only look at one controller, for `crease rig check`: what it is, whether it has an
//! error or warning, where the arm is, how fast its command port answers and how often its report
//! arrives. Nothing on the controller is changed and nothing moves.

use std::time::{Duration, Instant};

use rig::EePose;

use crate::arm::ArmConfig;
use crate::client::{ArmModel, Lite6Error};
use crate::codes::{ErrorCode, WarningCode};
use crate::protocol::MotionState;
use crate::session::Session;

/// What one controller said.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmProbe {
    pub model: ArmModel,
    /// The controller's whole version answer, e.g. `6,9,LI1003,DL1000,v2.0.0`.
    pub version: String,
    /// The error and warning present now (0: none).
    pub error: ErrorCode,
    pub warning: WarningCode,
    pub state: MotionState,
    /// The measured pose, table frame.
    pub pose: EePose,
    /// Round trips of read-only commands, one per call.
    pub reply_latencies: Vec<Duration>,
    /// Reports per second over the probe.
    pub report_rate_hz: Option<f64>,
}

/// How long the probe listens to the report before giving its rate.
const REPORT_LISTEN: Duration = Duration::from_millis(500);

/// Connects to `config`'s controller without changing anything on it, times `calls` state reads,
/// and listens to its report.
pub fn probe(config: &ArmConfig, calls: usize) -> Result<ArmProbe, Lite6Error> {
    let started = Instant::now();
    let mut session = Session::connect(config.endpoint)?;
    let (error, warning) = session.client.error_warning()?;
    let pose = config.base.to_table(session.client.tcp_pose()?);
    let mut state = session.client.state()?;
    let mut reply_latencies = Vec::with_capacity(calls);
    for _ in 0..calls {
        let sent = Instant::now();
        state = session.client.state()?;
        reply_latencies.push(sent.elapsed());
    }
    if let Some(rest) = REPORT_LISTEN.checked_sub(started.elapsed()) {
        std::thread::sleep(rest);
    }
    let report = session.reports.latest();
    if report.is_none() {
        return Err(Lite6Error::NoReport {
            addr: config.endpoint.report,
            timeout_ms: REPORT_LISTEN.as_millis() as u64,
        });
    }
    Ok(ArmProbe {
        model: session.model,
        version: session.version.text.clone(),
        error,
        warning,
        state,
        pose,
        reply_latencies,
        report_rate_hz: report.and_then(|r| r.rate_hz),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fake::{FakeController, FaultPlan};
    use crate::frames::BasePose;

    fn config(fake: &FakeController) -> ArmConfig {
        ArmConfig {
            name: "right".into(),
            endpoint: fake.endpoint(Duration::from_millis(300)),
            base: BasePose {
                position: [0.55, 0.0, 0.0],
                yaw: std::f64::consts::PI,
            },
            max_speed: 0.2,
            max_yaw_rate: 1.0,
            servo_rate_hz: 100.0,
            control_rate_hz: 50.0,
            report_max_age: Duration::from_millis(200),
        }
    }

    #[test]
    fn a_probe_reads_the_controller_and_changes_nothing() {
        let fake = FakeController::loopback(FaultPlan::default()).unwrap();
        fake.raise_error(31);
        let before = fake.arm();
        let probe = probe(&config(&fake), 20).unwrap();
        assert_eq!(probe.model, ArmModel::Lite6);
        assert!(probe.version.contains("v2.0.0"), "{}", probe.version);
        assert_eq!(probe.error, ErrorCode(31), "the error present is reported");
        assert_eq!(probe.reply_latencies.len(), 20);
        // The fake starts 87 mm in front of the base, which faces -x.
        assert!((probe.pose.position[0] - (0.55 - 0.087)).abs() < 1e-3);
        let rate = probe.report_rate_hz.unwrap();
        assert!((50.0..150.0).contains(&rate), "{rate} Hz");
        let after = fake.arm();
        assert_eq!(
            (after.error, after.enabled, after.mode, after.pose),
            (before.error, before.enabled, before.mode, before.pose),
            "nothing changed"
        );
        fake.shut_down();
    }
}
