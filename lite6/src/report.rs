//! The report connection (port 30003): read on a thread of its own, so the control loop reads
//! the newest pose without waiting, and knows how old it is. A dropped report connection is
//! reconnected in the background.

use std::io::BufReader;
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::protocol::RealReport;

/// How long the reader waits before reconnecting a dropped report connection.
const RECONNECT_AFTER: Duration = Duration::from_millis(200);

/// The newest report, when it arrived, and how often reports arrive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Received {
    pub report: RealReport,
    pub at: Instant,
    /// Reports per second, smoothed over the last several; `None` after the first.
    pub rate_hz: Option<f64>,
}

/// Weight of the newest interval in the smoothed report rate.
const RATE_SMOOTHING: f64 = 0.1;

/// Reads the report stream of one controller until dropped.
pub struct ReportReader {
    latest: Arc<Mutex<Option<Received>>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl ReportReader {
    /// Starts reading `addr`, each read allowed `timeout` before the connection counts as
    /// dropped.
    pub fn start(addr: SocketAddr, timeout: Duration) -> ReportReader {
        let latest = Arc::new(Mutex::new(None));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (latest, stop) = (latest.clone(), stop.clone());
            std::thread::spawn(move || read_until_stopped(addr, timeout, &latest, &stop))
        };
        ReportReader {
            latest,
            stop,
            thread: Some(thread),
        }
    }

    /// The newest report, if one has arrived.
    pub fn latest(&self) -> Option<Received> {
        *self.latest.lock().unwrap_or_else(|e| e.into_inner())
    }
}

impl Drop for ReportReader {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn read_until_stopped(
    addr: SocketAddr,
    timeout: Duration,
    latest: &Mutex<Option<Received>>,
    stop: &AtomicBool,
) {
    while !stop.load(Ordering::SeqCst) {
        let Ok(stream) = TcpStream::connect_timeout(&addr, timeout) else {
            std::thread::sleep(RECONNECT_AFTER);
            continue;
        };
        if stream.set_read_timeout(Some(timeout)).is_err() {
            continue;
        }
        let mut reader = BufReader::new(stream);
        while !stop.load(Ordering::SeqCst) {
            match RealReport::read(&mut reader) {
                Ok(report) => {
                    let mut latest = latest.lock().unwrap_or_else(|e| e.into_inner());
                    *latest = Some(received(report, latest.as_ref()));
                }
                Err(_) => break,
            }
        }
        std::thread::sleep(RECONNECT_AFTER);
    }
}

/// A report that arrived now, after `previous`.
fn received(report: RealReport, previous: Option<&Received>) -> Received {
    let at = Instant::now();
    let rate_hz = previous.map(|previous| {
        let interval_hz = 1.0 / (at - previous.at).as_secs_f64().max(1e-6);
        match previous.rate_hz {
            Some(rate) => rate + RATE_SMOOTHING * (interval_hz - rate),
            None => interval_hz,
        }
    });
    Received {
        report,
        at,
        rate_hz,
    }
}
