//! End-to-end: `crease fake-lite6` serves a controller that the Lite6 driver starts up, streams
//! servo targets to, and that faults on request with the controller's code.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use lite6::{Endpoint, ErrorCode, Lite6Error, Session};

#[test]
fn the_driver_starts_up_streams_and_sees_the_injected_collision() {
    let mut fake = Command::new(env!("CARGO_BIN_EXE_crease"))
        .args([
            "fake-lite6",
            "--listen",
            "127.0.0.1:0",
            "--report-listen",
            "127.0.0.1:0",
            "--error-after",
            "20:31",
            "--duration",
            "20",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(fake.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    // "fake Lite6 controller: commands on A, reports on B"
    let addr = |after: &str| {
        let rest = &line[line.find(after).unwrap() + after.len()..];
        rest.split([',', '\n']).next().unwrap().parse().unwrap()
    };
    let endpoint = Endpoint {
        command: addr("commands on "),
        report: addr("reports on "),
        timeout: Duration::from_millis(500),
    };
    let mut session = Session::start(endpoint).unwrap();
    let start = session.client.tcp_pose().unwrap();
    let mut sent = 0;
    let error = loop {
        let mut pose = start;
        pose[2] += sent as f32 * 0.5;
        match session.client.servo_cartesian(pose) {
            Ok(()) => sent += 1,
            Err(error) => break error,
        }
        std::thread::sleep(Duration::from_millis(10));
        assert!(sent < 100, "no fault after {sent} commands");
    };
    assert!(
        matches!(
            error,
            Lite6Error::Fault {
                code: ErrorCode(31),
                ..
            }
        ),
        "{error}"
    );
    assert_eq!(sent, 19, "the 20th servo command carries the fault");
    let _ = fake.kill();
    let _ = fake.wait();
}
