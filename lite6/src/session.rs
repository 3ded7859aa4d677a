//! One arm's controller brought up for servo streaming: the start-up sequence the vendor's SDK
//! and its users run, over a command connection, with the report read alongside.

use std::net::SocketAddr;
use std::time::Duration;

use crate::client::{ArmModel, CommandClient, Lite6Error, Mode, Version};
use crate::protocol::MotionState;
use crate::report::ReportReader;

/// Where one controller listens, and how long its replies may take.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Endpoint {
    pub command: SocketAddr,
    pub report: SocketAddr,
    pub timeout: Duration,
}

/// A controller ready to take servo targets.
pub struct Session {
    pub client: CommandClient,
    pub reports: ReportReader,
    pub version: Version,
    pub model: ArmModel,
}

impl Session {
    /// Connects and runs the start-up sequence: read the version and refuse an arm this driver
    /// does not drive (naming it), clean warnings and errors, enable the motors, servo mode,
    /// start. An error the clean cannot clear (the e-stop button still pressed) is reported with
    /// its code.
    pub fn start(endpoint: Endpoint) -> Result<Session, Lite6Error> {
        let mut session = Session::connect(endpoint)?;
        session.bring_up()?;
        Ok(session)
    }

    /// Connects, reads the version (refusing an arm this driver does not drive) and starts
    /// reading reports, changing nothing on the controller: what a reconnect does, so an error
    /// present stays for the operator to clear.
    pub fn connect(endpoint: Endpoint) -> Result<Session, Lite6Error> {
        let mut client = CommandClient::connect(endpoint.command, endpoint.timeout)?;
        let version = client.version()?;
        let Some(model) = version.model() else {
            return Err(Lite6Error::NotALite6 {
                addr: endpoint.command,
                found: format!(
                    "arm type {} with {} axes (`{}`)",
                    version.arm_type, version.axes, version.text
                ),
            });
        };
        Ok(Session {
            client,
            reports: ReportReader::start(endpoint.report, endpoint.timeout),
            version,
            model,
        })
    }

    /// Clean warnings and errors, enable the motors, servo mode, start.
    pub fn bring_up(&mut self) -> Result<(), Lite6Error> {
        let client = &mut self.client;
        client.clean_error_and_warning()?;
        client.motion_enable(true)?;
        client.set_mode(Mode::Servo)?;
        client.set_state(MotionState::Start)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fake::{FakeController, FakeOptions};

    fn fake(options: FakeOptions) -> (FakeController, Endpoint) {
        let any = "127.0.0.1:0".parse().unwrap();
        let fake = FakeController::start(any, any, options).unwrap();
        let endpoint = fake.endpoint(Duration::from_millis(500));
        (fake, endpoint)
    }

    #[test]
    fn start_up_leaves_the_arm_enabled_in_servo_mode_and_reporting() {
        let (fake, endpoint) = fake(FakeOptions::default());
        let session = Session::start(endpoint).unwrap();
        assert_eq!(session.model, ArmModel::Lite6);
        let arm = fake.arm();
        assert!(arm.enabled && arm.mode == 1, "{arm:?}");
        assert_eq!(arm.state, MotionState::Ready);
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        while session.reports.latest().is_none() && std::time::Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
        let received = session.reports.latest().expect("a report");
        assert!(received.at.elapsed() < Duration::from_secs(1));
        assert_eq!(received.report.pose, FakeOptions::default().start_pose);
        fake.shut_down();
    }

    #[test]
    fn a_controller_of_another_arm_is_refused_by_name() {
        let (fake, endpoint) = fake(FakeOptions {
            version: "6,12,FX1000,DL1000,v2.3.0".into(),
            ..FakeOptions::default()
        });
        let error = Session::start(endpoint).err().expect("refused");
        assert!(matches!(error, Lite6Error::NotALite6 { .. }), "{error}");
        assert!(error.to_string().contains("arm type 12"), "{error}");
        assert!(!fake.arm().enabled, "nothing was enabled");
        fake.shut_down();
    }

    #[test]
    fn connecting_again_leaves_an_error_for_the_operator_and_start_up_clears_it() {
        let (fake, endpoint) = fake(FakeOptions::default());
        fake.raise_error(31);
        let session = Session::connect(endpoint).unwrap();
        assert_eq!(session.model, ArmModel::Lite6);
        assert_eq!(
            fake.arm().error,
            31,
            "a reconnect changes nothing on the controller"
        );
        Session::start(endpoint).unwrap();
        assert_eq!(fake.arm().error, 0);
        fake.shut_down();
    }

    #[test]
    fn a_pressed_estop_button_fails_start_up_with_its_code_until_released() {
        let (fake, endpoint) = fake(FakeOptions::default());
        fake.press_estop(true);
        let error = Session::start(endpoint).err().expect("refused");
        assert!(
            error.to_string().contains("C1: the emergency stop button"),
            "{error}"
        );
        fake.press_estop(false);
        assert!(Session::start(endpoint).is_ok());
        fake.shut_down();
    }
}
