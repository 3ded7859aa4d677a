//! `crease fake-lite6`: a fake Lite6 controller ([`lite6::fake`]) on the network, for demos and
//! driver work without an arm: it answers the command port, pushes the 30003 report, moves at the
//! arm's speed limit and fails on request like the hardware.

use std::io::Write as _;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;
use lite6::fake::{FakeController, FakeOptions, FaultPlan, ServoRecord};

#[derive(Args)]
pub struct FakeLite6Args {
    /// Address of the command port (a real controller's is port 502).
    #[arg(long, default_value = "127.0.0.1:502")]
    listen: SocketAddr,
    /// Address of the 100 Hz report (a real controller's is port 30003).
    #[arg(long, default_value = "127.0.0.1:30003")]
    report_listen: SocketAddr,
    /// What `get_version` answers (axes, arm type 9 = Lite6, model, box, firmware).
    #[arg(long, default_value = "6,9,LI1003,DL1000,v2.0.0")]
    version: String,
    /// Raise controller error CODE after N servo commands, written N:CODE (e.g. 500:31, a
    /// collision).
    #[arg(long, value_parser = parse_error_after)]
    error_after: Option<(u64, u8)>,
    /// Close the connection after this many commands (a pulled cable).
    #[arg(long)]
    drop_after: Option<u64>,
    /// Answer every command this many milliseconds late.
    #[arg(long, default_value_t = 0)]
    reply_delay_ms: u64,
    /// Stop sending reports after this many on a connection, keeping it open (a hung report
    /// thread): the driver must fault within its report deadline.
    #[arg(long)]
    silence_reports_after: Option<u64>,
    /// Stop after this many seconds (default: run until interrupted).
    #[arg(long)]
    duration: Option<f64>,
    /// When stopping after --duration, write every servo target received here, one JSON
    /// object per line (`t` seconds, `pose` in the arm's base frame, mm and rad).
    #[arg(long, requires = "duration")]
    log: Option<PathBuf>,
}

/// Parses `N:CODE`.
fn parse_error_after(text: &str) -> Result<(u64, u8), String> {
    let parse = || {
        let (n, code) = text.split_once(':')?;
        Some((n.parse().ok()?, code.parse().ok()?))
    };
    parse().ok_or_else(|| format!("`{text}`: write N:CODE, e.g. 500:31"))
}

pub fn run(args: FakeLite6Args) -> Result<()> {
    let options = FakeOptions {
        version: args.version,
        faults: FaultPlan {
            error_after: args.error_after,
            drop_after: args.drop_after,
            reply_delay: Duration::from_millis(args.reply_delay_ms),
            silence_reports_after: args.silence_reports_after,
        },
        ..FakeOptions::default()
    };
    let fake = FakeController::start(args.listen, args.report_listen, options)
        .with_context(|| format!("listening on {} and {}", args.listen, args.report_listen))?;
    println!(
        "fake Lite6 controller: commands on {}, reports on {}",
        fake.command_addr(),
        fake.report_addr()
    );
    let started = Instant::now();
    let deadline = args.duration.map(Duration::from_secs_f64);
    while deadline.is_none_or(|d| started.elapsed() < d) {
        std::thread::sleep(Duration::from_millis(100));
    }
    if let Some(path) = &args.log {
        write_log(path, &fake.servo_log())
            .with_context(|| format!("writing the servo log {}", path.display()))?;
    }
    fake.shut_down();
    Ok(())
}

fn write_log(path: &Path, log: &[ServoRecord]) -> Result<()> {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
    for record in log {
        serde_json::to_writer(&mut out, record)?;
        out.write_all(b"\n")?;
    }
    out.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_injected_error_is_written_as_count_and_code() {
        assert_eq!(parse_error_after("500:31"), Ok((500, 31)));
        for bad in ["500", "x:31", "500:300"] {
            assert!(
                parse_error_after(bad).unwrap_err().contains("N:CODE"),
                "{bad}"
            );
        }
    }
}
