//! A rig file's arms and cameras as one [`Rig`], each arm started by its driver, with the task
//! the operator chose for them (a real rig has no task of its own).

use std::time::Duration;

use anyhow::Context as _;
use cameras::V4l2Camera;
use rig::Camera as _;
use rig::{
    ArmPair, ArmSide, CameraFrame, DeviceStatus, EStopLine, PerArm, Rig, RigDescription, RigError,
    RigFault, RigState, Robot, SafeCommand,
};

use crate::live::{LiveRig, TaskInfo};
use crate::rig_file::RigFile;

/// How long an opened arm may take to send its first state.
const FIRST_REPORT_TIMEOUT: Duration = Duration::from_secs(2);

/// A rig file's arms and cameras.
pub struct HardwareRig {
    arms: ArmPair,
    cameras: Vec<V4l2Camera>,
    /// The newest frame handed on from each camera, so none is handed on twice.
    last_frame_ns: Vec<Option<u64>>,
    description: RigDescription,
    task: TaskInfo,
}

impl HardwareRig {
    /// Brings both arms of `file` up (each one's start-up sequence) and starts the cameras, their
    /// frames on the arms' clock.
    pub fn open(file: &RigFile, task: TaskInfo) -> anyhow::Result<HardwareRig> {
        let camera_configs = cameras::config::parse(&file.file, &file.cameras)?;
        let arms = open_arms(file)
            .with_context(|| format!("{}: starting the arms", file.file.display()))?;
        let cameras = camera_configs
            .iter()
            .map(|camera| camera.open(arms.epoch()))
            .collect::<Result<Vec<_>, _>>()
            .with_context(|| format!("{}: starting the cameras", file.file.display()))?;
        let description = RigDescription {
            cameras: cameras.iter().map(|c| c.description().clone()).collect(),
            ..file.description.clone()
        };
        Ok(HardwareRig {
            last_frame_ns: vec![None; cameras.len()],
            arms,
            cameras,
            description,
            task,
        })
    }
}

/// Starts both arms of `file` by their drivers and waits for each one's first state.
pub fn open_arms(file: &RigFile) -> Result<ArmPair, RigError> {
    let arms = PerArm {
        left: file.arms.get(ArmSide::Left).start()?,
        right: file.arms.get(ArmSide::Right).start()?,
    };
    ArmPair::start(file.description.clone(), arms, FIRST_REPORT_TIMEOUT)
}

impl Robot for HardwareRig {
    fn description(&self) -> &RigDescription {
        &self.description
    }

    fn read_state(&mut self) -> Result<RigState, RigError> {
        self.arms.read_state()
    }

    fn send(&mut self, command: &SafeCommand) -> Result<(), RigError> {
        self.arms.send(command)
    }
}

impl Rig for HardwareRig {
    fn advance(&mut self, dt_s: f64) {
        self.arms.advance(dt_s)
    }

    /// Each camera's newest frame if it is new; a camera's fault is in [`Rig::faults`].
    fn capture(&mut self) -> Result<Vec<CameraFrame>, RigError> {
        let mut frames = Vec::new();
        for (camera, last) in self.cameras.iter_mut().zip(&mut self.last_frame_ns) {
            if let Ok(frame) = camera.capture()
                && last.is_none_or(|ns| frame.capture_ns > ns)
            {
                *last = Some(frame.capture_ns);
                frames.push(frame);
            }
        }
        Ok(frames)
    }

    fn faults(&self) -> Vec<RigFault> {
        let cameras = self
            .cameras
            .iter()
            .filter_map(|c| c.fault().map(RigFault::from));
        self.arms.faults().into_iter().chain(cameras).collect()
    }

    fn devices(&self) -> Vec<DeviceStatus> {
        let cameras = self.cameras.iter().map(V4l2Camera::status);
        self.arms.devices().into_iter().chain(cameras).collect()
    }

    fn emergency_stop(&mut self) {
        self.arms.emergency_stop()
    }

    fn estop_line(&self) -> Option<EStopLine> {
        self.arms.estop_line()
    }

    /// The arms' start-up sequences; a camera clears itself when its frames come back.
    fn clear_faults(&mut self) -> Result<(), RigError> {
        self.arms.clear_faults()
    }
}

impl LiveRig for HardwareRig {
    fn task(&self) -> TaskInfo {
        self.task.clone()
    }

    /// The operator lays out the next garment by hand.
    fn reset(&mut self, _seed: u64) {}
}

#[cfg(test)]
mod tests {
    use std::path::Path;
    use std::time::Duration;

    use lite6::fake::loopback_pair;
    use rig::{Rig, Robot};

    use super::*;

    #[test]
    fn a_rig_file_opens_both_lite6_arms_on_their_controllers() {
        let (fakes, text) = loopback_pair(Duration::from_millis(300)).unwrap();
        let file = RigFile::parse(Path::new("loopback.toml"), &text).unwrap();
        let mut pair = open_arms(&file).unwrap();
        let state = pair.read_state().expect("readable once open");
        let devices = pair.devices();
        assert_eq!(devices.len(), 2);
        assert!(devices.iter().all(|d| d.fault.is_none()), "{devices:?}");
        assert_eq!(devices[1].device, "right arm");
        // The fakes start at x = 87 mm in their base frames: inwards from each base.
        assert!((state.arms.left.pose.position[0] - (-0.55 + 0.087)).abs() < 1e-3);
        assert!((state.arms.right.pose.position[0] - (0.55 - 0.087)).abs() < 1e-3);
        assert_eq!(pair.description().name, "fake-arms");
        drop(pair);
        fakes.left.shut_down();
        fakes.right.shut_down();
    }
}
