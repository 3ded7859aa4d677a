//! A stand-in headset: speaks the Quest2ROS app's side of the protocol (handshake check,
//! registrations, keepalives, reconnect after a lost connection) and plays a controller
//! trajectory from a script, so tests, demos and the benchmark need no Quest.
//!
//! # Script format (TOML)
//! ```toml
//! rate_hz = 72.0          # frames per second per topic (optional, default 72)
//! repeat = false          # loop the script (optional)
//!
//! [[key]]                 # keyframes, in time order per hand
//! t = 0.0                 # seconds from the start
//! hand = "right"          # "left" or "right"
//! position = [0.0, 1.0, 0.4]      # app frame (Unity: metres, Y up, left-handed)
//! orientation = [0.0, 0.0, 0.0, 1.0]  # x, y, z, w (optional, default identity)
//! grip = 1.0              # press_middle, 0..1 (optional, default 0)
//! trigger = 0.0           # press_index, 0..1 (optional, default 0)
//! upper = false           # B / Y (optional)
//! lower = false           # A / X (optional)
//! ```
//! Positions and orientations are interpolated between keyframes of the same hand; grip,
//! trigger and buttons keep a keyframe's value until the next one. A recorded trajectory is the
//! same format with one keyframe per recorded sample ([`HeadsetScript::to_toml`] writes it).

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::net::TcpStream;

use super::connection::Connection;
use super::frame::Frame;
use super::protocol::{Hand, SystemCommand, TopicKind, topic_name};
use super::ros1::{Header, Ovr2RosInputs, PoseStamped, Ros1Message, Twist};
use rig::PerArm;

/// A controller trajectory with button presses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadsetScript {
    /// Frames per second on each topic.
    #[serde(default = "default_rate")]
    pub rate_hz: f64,
    /// Start again from the top at the end.
    #[serde(default)]
    pub repeat: bool,
    /// Keyframes, in time order per hand.
    #[serde(rename = "key")]
    pub keys: Vec<Keyframe>,
}

/// The script `crease quest-sim` plays without `--script`: the right hand engages, moves the
/// right arm 15 cm left (towards the table centre) and 10 cm away while closing the gripper, releases, moves back
/// released (the arm holds), re-engages and lifts 5 cm; the left hand stays released.
pub const DEMO_SCRIPT: &str = r#"
rate_hz = 72.0

[[key]]
t = 0.0
hand = "left"
position = [-0.2, 1.0, 0.3]

[[key]]
t = 0.0
hand = "right"
position = [0.2, 1.0, 0.3]

[[key]]
t = 0.5
hand = "right"
position = [0.2, 1.0, 0.3]
grip = 1.0

[[key]]
t = 2.5
hand = "right"
position = [0.05, 1.0, 0.4]
grip = 1.0
trigger = 1.0

[[key]]
t = 3.0
hand = "right"
position = [0.05, 1.0, 0.4]
trigger = 1.0

[[key]]
t = 4.0
hand = "right"
position = [0.2, 1.0, 0.3]

[[key]]
t = 4.5
hand = "right"
position = [0.2, 1.0, 0.3]
grip = 1.0
trigger = 1.0

[[key]]
t = 5.5
hand = "right"
position = [0.2, 1.05, 0.3]
grip = 1.0
trigger = 1.0

[[key]]
t = 6.0
hand = "right"
position = [0.2, 1.05, 0.3]
trigger = 1.0
"#;

impl HeadsetScript {
    /// The built-in demo ([`DEMO_SCRIPT`]).
    pub fn demo() -> HeadsetScript {
        HeadsetScript::parse(DEMO_SCRIPT, "the built-in demo script")
            .expect("the demo script is valid")
    }
}

fn default_rate() -> f64 {
    72.0
}

/// One hand's state at one instant of a script.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Keyframe {
    /// Seconds from the start of the script.
    pub t: f64,
    pub hand: Hand,
    /// App frame, metres.
    pub position: [f64; 3],
    /// x, y, z, w.
    #[serde(default = "identity")]
    pub orientation: [f64; 4],
    #[serde(default)]
    pub grip: f32,
    #[serde(default)]
    pub trigger: f32,
    #[serde(default)]
    pub upper: bool,
    #[serde(default)]
    pub lower: bool,
}

fn identity() -> [f64; 4] {
    [0.0, 0.0, 0.0, 1.0]
}

/// What a script says about one hand at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct HandSample {
    pub pose: PoseStamped,
    pub inputs: Ovr2RosInputs,
}

/// A script that cannot be played, with where the problem is.
#[derive(Debug, thiserror::Error)]
pub enum ScriptError {
    #[error("{path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: not a headset script: {detail}")]
    Parse { path: String, detail: String },
    #[error("{path}: {detail}")]
    Invalid { path: String, detail: String },
}

impl HeadsetScript {
    /// Reads and checks a TOML script file.
    pub fn load(path: &std::path::Path) -> Result<HeadsetScript, ScriptError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ScriptError::Read {
            path: name.clone(),
            source,
        })?;
        HeadsetScript::parse(&text, &name)
    }

    /// Parses and checks a TOML script; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<HeadsetScript, ScriptError> {
        let script: HeadsetScript = toml::from_str(text).map_err(|e| ScriptError::Parse {
            path: origin.to_owned(),
            detail: e.to_string(),
        })?;
        script.validate().map_err(|detail| ScriptError::Invalid {
            path: origin.to_owned(),
            detail,
        })?;
        Ok(script)
    }

    /// The script as TOML, e.g. to save a recorded trajectory.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a script always serialises")
    }

    fn validate(&self) -> Result<(), String> {
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0 && self.rate_hz <= 10_000.0) {
            return Err(format!("rate_hz {} is not in (0, 10000]", self.rate_hz));
        }
        if self.keys.is_empty() {
            return Err("the script has no [[key]] entries".into());
        }
        for hand in Hand::BOTH {
            let mut previous = f64::NEG_INFINITY;
            for (i, key) in self.keys.iter().enumerate().filter(|(_, k)| k.hand == hand) {
                let numbers = key.position.iter().chain(&key.orientation);
                if !key.t.is_finite() || !numbers.clone().all(|v| v.is_finite()) {
                    return Err(format!("key {} has a non-finite number", i + 1));
                }
                if key.t < previous {
                    return Err(format!(
                        "key {} (t = {}) is earlier than the {hand} hand's previous key",
                        i + 1,
                        key.t
                    ));
                }
                let norm = key.orientation.iter().map(|q| q * q).sum::<f64>().sqrt();
                if (norm - 1.0).abs() > 1e-3 {
                    return Err(format!(
                        "key {} has a non-unit orientation (norm {norm})",
                        i + 1
                    ));
                }
                previous = key.t;
            }
        }
        Ok(())
    }

    /// When the script ends, seconds.
    pub fn duration_s(&self) -> f64 {
        self.keys.iter().map(|k| k.t).fold(0.0, f64::max)
    }

    /// Each hand's state at `t` seconds (wrapped when the script repeats); `None` for a hand
    /// with no keyframes.
    pub fn sample(&self, t: f64) -> PerArm<Option<HandSample>> {
        let duration = self.duration_s();
        let t = if self.repeat && duration > 0.0 {
            t.rem_euclid(duration)
        } else {
            t
        };
        PerArm::default().map(|hand, _: &()| self.sample_hand(hand, t))
    }

    fn sample_hand(&self, hand: Hand, t: f64) -> Option<HandSample> {
        let keys: Vec<&Keyframe> = self.keys.iter().filter(|k| k.hand == hand).collect();
        let after = keys.iter().position(|k| k.t > t);
        let (a, b) = match after {
            None => (*keys.last()?, *keys.last()?),
            Some(0) => (keys[0], keys[0]),
            Some(i) => (keys[i - 1], keys[i]),
        };
        let s = if b.t > a.t {
            ((t - a.t) / (b.t - a.t)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let position = [0, 1, 2].map(|i| a.position[i] + s * (b.position[i] - a.position[i]));
        // Normalised linear interpolation along the shorter arc.
        let sign = if dot4(a.orientation, b.orientation) < 0.0 {
            -1.0
        } else {
            1.0
        };
        let q = [0, 1, 2, 3]
            .map(|i| a.orientation[i] + s * (sign * b.orientation[i] - a.orientation[i]));
        let n = dot4(q, q).sqrt();
        Some(HandSample {
            pose: PoseStamped {
                header: Header::default(),
                position,
                orientation: q.map(|v| v / n),
            },
            inputs: Ovr2RosInputs {
                button_upper: a.upper,
                button_lower: a.lower,
                thumb_stick_horizontal: 0.0,
                thumb_stick_vertical: 0.0,
                press_index: a.trigger,
                press_middle: a.grip,
            },
        })
    }
}

fn dot4(a: [f64; 4], b: [f64; 4]) -> f64 {
    (0..4).map(|i| a[i] * b[i]).sum()
}

/// Where and how to play.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadsetOptions {
    /// The endpoint, `host:port`.
    pub connect: String,
    /// Overrides the script's rate.
    pub rate_hz: Option<f64>,
    /// Wait before reconnecting after a lost connection (the app waits about 1 s).
    pub reconnect_delay: Duration,
    /// Stop after this long even if the script repeats or the endpoint is unreachable.
    pub max_duration: Option<Duration>,
}

impl HeadsetOptions {
    /// Options for `connect` with the app's timings.
    pub fn new(connect: impl Into<String>) -> Self {
        HeadsetOptions {
            connect: connect.into(),
            rate_hz: None,
            reconnect_delay: Duration::from_secs(1),
            max_duration: None,
        }
    }
}

/// What a headset run did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct HeadsetReport {
    /// Pose frames sent, both hands.
    pub pose_frames: u64,
    /// All frames sent, keepalives and registrations included.
    pub frames_sent: u64,
    /// Connections made (more than one means it reconnected).
    pub connections: u64,
    /// Haptic feedback frames received.
    pub haptic_frames: u64,
    /// The largest haptic amplitude received.
    pub max_haptic_amplitude: f32,
    /// Why connections ended, in order.
    pub disconnects: Vec<String>,
}

/// The stand-in headset, running on a thread of its own.
pub struct StandInHeadset {
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<HeadsetReport>>,
}

impl StandInHeadset {
    /// Starts playing `script` towards `options.connect`.
    pub fn spawn(options: HeadsetOptions, script: HeadsetScript) -> std::io::Result<Self> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let (stop, stopped) = tokio::sync::oneshot::channel();
        let thread = std::thread::Builder::new()
            .name("stand-in-headset".into())
            .spawn(move || runtime.block_on(play(options, script, stopped)))?;
        Ok(StandInHeadset {
            stop: Some(stop),
            thread: Some(thread),
        })
    }

    /// Waits for the script (or `max_duration`) to end.
    pub fn join(mut self) -> HeadsetReport {
        self.thread
            .take()
            .expect("joined once")
            .join()
            .unwrap_or_default()
    }

    /// Stops playing now and returns what was done.
    pub fn stop(mut self) -> HeadsetReport {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.join()
    }
}

impl Drop for StandInHeadset {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Plays the script until it ends, `max_duration` passes or `stopped` fires, reconnecting after
/// every lost connection. The script clock runs on across reconnects, as a hand would.
pub async fn play(
    options: HeadsetOptions,
    script: HeadsetScript,
    mut stopped: tokio::sync::oneshot::Receiver<()>,
) -> HeadsetReport {
    let start = Instant::now();
    let mut report = HeadsetReport::default();
    let end = options
        .max_duration
        .map(|d| start + d)
        .or_else(|| (!script.repeat).then(|| start + Duration::from_secs_f64(script.duration_s())));
    loop {
        let session = tokio::select! {
            result = session(&options, &script, start, end, &mut report) => result,
            _ = &mut stopped => return report,
        };
        match session {
            Ok(()) => return report,
            Err(why) => report.disconnects.push(why),
        }
        if end.is_some_and(|e| Instant::now() >= e) {
            return report;
        }
        tokio::select! {
            () = tokio::time::sleep(options.reconnect_delay) => {}
            _ = &mut stopped => return report,
        }
    }
}

/// One connection: registrations, then frames at the rate until the script ends.
async fn session(
    options: &HeadsetOptions,
    script: &HeadsetScript,
    start: Instant,
    end: Option<Instant>,
    report: &mut HeadsetReport,
) -> Result<(), String> {
    let socket = TcpStream::connect(&options.connect)
        .await
        .map_err(|e| format!("cannot connect to {}: {e}", options.connect))?;
    socket.set_nodelay(true).map_err(|e| e.to_string())?;
    let peer: SocketAddr = socket.peer_addr().map_err(|e| e.to_string())?;
    let mut connection = Connection::new(socket);
    let first = tokio::time::timeout(Duration::from_secs(2), connection.read_frame())
        .await
        .map_err(|_| format!("{peer} sent no handshake"))?
        .map_err(|e| format!("{peer}: {e}"))?
        .ok_or_else(|| format!("{peer} closed before the handshake"))?;
    if first.destination != "__handshake" {
        return Err(format!(
            "{peer} opened with {:?}, not __handshake",
            first.destination
        ));
    }
    report.connections += 1;
    let mut registrations = vec![Frame::keepalive(), SystemCommand::TopicList.to_frame()];
    for hand in Hand::BOTH {
        for kind in [TopicKind::Pose, TopicKind::Twist, TopicKind::Inputs] {
            registrations.push(
                SystemCommand::Publish {
                    topic: topic_name(hand, kind),
                    message_name: kind.message_type().to_owned(),
                }
                .to_frame(),
            );
        }
        let kind = TopicKind::HapticFeedback;
        registrations.push(
            SystemCommand::Subscribe {
                topic: topic_name(hand, kind),
                message_name: kind.message_type().to_owned(),
            }
            .to_frame(),
        );
    }
    connection
        .write_frames(&registrations)
        .await
        .map_err(|e| e.to_string())?;
    report.frames_sent += registrations.len() as u64;

    let rate = options.rate_hz.unwrap_or(script.rate_hz);
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut previous: PerArm<Option<([f64; 3], Instant)>> = PerArm::default();
    let mut seq = 0u32;
    let mut frames = Vec::with_capacity(6);
    loop {
        tokio::select! {
            _ = ticker.tick() => {
                let now = Instant::now();
                if end.is_some_and(|e| now >= e) {
                    return Ok(());
                }
                let t = now.duration_since(start).as_secs_f64();
                frames.clear();
                seq = seq.wrapping_add(1);
                for (hand, sample) in script.sample(t).iter() {
                    let Some(sample) = sample else { continue };
                    let mut pose = sample.pose.clone();
                    pose.header.seq = seq;
                    pose.header.stamp_sec = t as u32;
                    pose.header.stamp_nsec = (t.fract() * 1e9) as u32;
                    let linear = match previous.get(hand) {
                        Some((p, at)) if now > *at => {
                            let dt = now.duration_since(*at).as_secs_f64();
                            [0, 1, 2].map(|i| (pose.position[i] - p[i]) / dt)
                        }
                        _ => [0.0; 3],
                    };
                    *previous.get_mut(hand) = Some((pose.position, now));
                    frames.push(Frame::new(topic_name(hand, TopicKind::Inputs), sample.inputs.to_bytes()));
                    frames.push(Frame::new(topic_name(hand, TopicKind::Twist), Twist { linear, angular: [0.0; 3] }.to_bytes()));
                    frames.push(Frame::new(topic_name(hand, TopicKind::Pose), pose.to_bytes()));
                    report.pose_frames += 1;
                }
                if frames.is_empty() {
                    frames.push(Frame::keepalive());
                }
                connection.write_frames(&frames).await.map_err(|e| format!("{peer}: {e}"))?;
                report.frames_sent += frames.len() as u64;
            }
            read = connection.read_frame() => {
                match read {
                    Ok(Some(frame)) => {
                        if let Some((_, TopicKind::HapticFeedback)) = super::protocol::parse_topic(&frame.destination)
                            && let Ok(h) = super::ros1::Ovr2RosHapticFeedback::decode(&frame.payload)
                        {
                            report.haptic_frames += 1;
                            report.max_haptic_amplitude = report.max_haptic_amplitude.max(h.amplitude);
                        }
                    }
                    Ok(None) => return Err(format!("{peer} closed the connection")),
                    Err(e) => return Err(format!("{peer}: {e}")),
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SCRIPT: &str = r#"
rate_hz = 100.0
[[key]]
t = 0.0
hand = "right"
position = [0.0, 1.0, 0.0]
grip = 1.0
[[key]]
t = 2.0
hand = "right"
position = [0.2, 1.0, 0.0]
orientation = [0.0, 0.7071067811865476, 0.0, 0.7071067811865476]
trigger = 1.0
"#;

    #[test]
    fn scripts_interpolate_poses_and_hold_buttons_until_the_next_key() {
        let script = HeadsetScript::parse(SCRIPT, "test").unwrap();
        let mid = script.sample(1.0);
        assert!(mid.left.is_none());
        let right = mid.right.unwrap();
        assert!((right.pose.position[0] - 0.1).abs() < 1e-12);
        assert_eq!(right.inputs.press_middle, 1.0);
        assert_eq!(right.inputs.press_index, 0.0);
        let q = right.pose.orientation;
        assert!((dot4(q, q) - 1.0).abs() < 1e-12);
        let end = script.sample(5.0).right.unwrap();
        assert_eq!(end.pose.position, [0.2, 1.0, 0.0]);
        assert_eq!(end.inputs.press_index, 1.0);
        assert_eq!(
            HeadsetScript::parse(&script.to_toml(), "again").unwrap(),
            script
        );
    }

    #[test]
    fn the_demo_script_parses_and_lasts_six_seconds() {
        assert_eq!(HeadsetScript::demo().duration_s(), 6.0);
    }

    #[test]
    fn bad_scripts_are_refused_with_the_key_named() {
        let out_of_order = SCRIPT.replace("t = 2.0", "t = -1.0");
        let error = HeadsetScript::parse(&out_of_order, "s.toml")
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("s.toml") && error.contains("key 2"),
            "{error}"
        );
        let skew = SCRIPT.replace(
            "0.7071067811865476, 0.0, 0.7071067811865476",
            "0.5, 0.0, 0.5",
        );
        let error = HeadsetScript::parse(&skew, "s.toml")
            .unwrap_err()
            .to_string();
        assert!(error.contains("non-unit"), "{error}");
        let error = HeadsetScript::parse("rate_hz = 5.0\nkey = []", "e.toml")
            .unwrap_err()
            .to_string();
        assert!(error.contains("no [[key]]"), "{error}");
        let error = HeadsetScript::parse("nonsense = 1", "n.toml")
            .unwrap_err()
            .to_string();
        assert!(error.contains("n.toml"), "{error}");
    }
}
