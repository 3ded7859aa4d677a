//! The traits a robot, a camera and a whole rig implement: the simulated rig now, Lite6 arms and
//! UVC cameras later. All are driven from the control loop's thread, hence `Send`.

use std::sync::Arc;

use crate::camera::CameraFrame;
use crate::description::{CameraDescription, RigDescription};
use crate::safety::SafeCommand;
use crate::state::RigState;

/// Why hardware could not do what was asked.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("{device} is not connected: {detail}")]
    Disconnected { device: String, detail: String },
    #[error("{device} did not answer within {timeout_ms} ms")]
    Timeout { device: String, timeout_ms: u64 },
    #[error("{device} reported a fault: {detail}")]
    Fault { device: String, detail: String },
    #[error("{device}: I/O error: {source}")]
    Io {
        device: String,
        #[source]
        source: std::io::Error,
    },
}

/// A fault of a rig's hardware, as the operator is shown it: which device, and what it reports
/// (an arm controller's error code with its meaning, a lost connection).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RigFault {
    pub device: String,
    pub detail: String,
}

impl std::fmt::Display for RigFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.device, self.detail)
    }
}

/// One device of a rig (an arm controller, a camera) as the connection panel lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceStatus {
    /// Which device, as faults name it (`left arm`).
    pub device: String,
    /// Why it is not working, with the hardware's code and meaning; `None` while it works.
    pub fault: Option<String>,
    /// How often it reports (an arm's state, a camera's frames), per second.
    pub rate_hz: Option<f64>,
    /// Age of the newest report or frame.
    pub last_heard: Option<std::time::Duration>,
    /// How long its last command took to be answered.
    pub reply_latency: Option<std::time::Duration>,
}

/// The arms of a rig, commanded together so bimanual actions stay synchronised.
pub trait Robot: Send {
    /// What this rig is.
    fn description(&self) -> &RigDescription;

    /// The latest measured state of both arms.
    fn read_state(&mut self) -> Result<RigState, RigError>;

    /// Sends targets to both arms. Only the safety filter makes a [`SafeCommand`], so nothing
    /// unfiltered can reach an arm.
    fn send(&mut self, command: &SafeCommand) -> Result<(), RigError>;
}

/// Stops a rig's hardware from any thread, apart from its control loop: the window pulls it
/// when the operator presses the e-stop, so a control thread that hangs or died cannot swallow
/// the stop. Pulling must be quick and never block (it raises a flag that the hardware's own
/// thread acts on); the loop's latch is engaged as well, through the loop.
#[derive(Clone)]
pub struct EStopLine(Arc<dyn Fn() + Send + Sync>);

impl EStopLine {
    /// A line that calls `stop` when pulled.
    pub fn new(stop: impl Fn() + Send + Sync + 'static) -> Self {
        EStopLine(Arc::new(stop))
    }

    /// Stops the hardware now.
    pub fn pull(&self) {
        (self.0)()
    }
}

impl std::fmt::Debug for EStopLine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("EStopLine")
    }
}

/// One camera.
pub trait Camera: Send {
    /// What this camera is.
    fn description(&self) -> &CameraDescription;

    /// The next frame, with its capture time.
    fn capture(&mut self) -> Result<CameraFrame, RigError>;
}

/// A whole rig as the control loop drives it: the arms, the clock and the cameras. The
/// simulated rig advances its clock when told; hardware's runs by itself.
pub trait Rig: Robot {
    /// Lets `dt_s` seconds pass: physics for a simulated rig, nothing for hardware.
    fn advance(&mut self, dt_s: f64);

    /// Camera frames that became available since the last call (each camera at its own rate).
    fn capture(&mut self) -> Result<Vec<CameraFrame>, RigError>;

    /// Named points of the scene, table frame, metres, in a fixed order: the simulated garment's
    /// landmarks (a low-dimensional policy's input). None on a rig that tracks none.
    fn landmarks(&self) -> Vec<(String, [f64; 3])> {
        Vec::new()
    }

    /// The hardware's faults now; none on a healthy rig. The control loop latches its e-stop on
    /// a fault, so nothing moves until the operator clears it.
    fn faults(&self) -> Vec<RigFault> {
        Vec::new()
    }

    /// Each device's connection, for the operator; none on a rig without devices of its own.
    fn devices(&self) -> Vec<DeviceStatus> {
        Vec::new()
    }

    /// The e-stop was engaged: stop the hardware itself now (an arm controller's stop state),
    /// beyond the hold the safety filter commands.
    fn emergency_stop(&mut self) {}

    /// The same stop for other threads, where the hardware has its own (none on a simulated
    /// rig, which only moves when its loop ticks).
    fn estop_line(&self) -> Option<EStopLine> {
        None
    }

    /// The operator cleared the e-stop: bring faulted hardware up again (an arm's start-up
    /// sequence). A rig that cannot stays faulted, and the loop latches again.
    fn clear_faults(&mut self) -> Result<(), RigError> {
        Ok(())
    }
}

/// A boxed robot is a robot, so a loop can drive whichever rig was opened at run time.
impl<R: Robot + ?Sized> Robot for Box<R> {
    fn description(&self) -> &RigDescription {
        (**self).description()
    }

    fn read_state(&mut self) -> Result<RigState, RigError> {
        (**self).read_state()
    }

    fn send(&mut self, command: &SafeCommand) -> Result<(), RigError> {
        (**self).send(command)
    }
}

/// A boxed rig is a rig.
impl<R: Rig + ?Sized> Rig for Box<R> {
    fn advance(&mut self, dt_s: f64) {
        (**self).advance(dt_s)
    }

    fn landmarks(&self) -> Vec<(String, [f64; 3])> {
        (**self).landmarks()
    }

    fn faults(&self) -> Vec<RigFault> {
        (**self).faults()
    }

    fn devices(&self) -> Vec<DeviceStatus> {
        (**self).devices()
    }

    fn emergency_stop(&mut self) {
        (**self).emergency_stop()
    }

    fn estop_line(&self) -> Option<EStopLine> {
        (**self).estop_line()
    }

    fn clear_faults(&mut self) -> Result<(), RigError> {
        (**self).clear_faults()
    }

    fn capture(&mut self) -> Result<Vec<CameraFrame>, RigError> {
        (**self).capture()
    }
}
