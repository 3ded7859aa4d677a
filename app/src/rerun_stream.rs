//! Streaming to a Rerun viewer: the live rig (cameras, arm poses and targets, who is in control,
//! the policy's predicted chunk) and recorded episodes, on one `rig_time` timeline, over gRPC
//! to a viewer (started when none listens, [`crate::rerun_viewer`]) or into an `.rrd` file it
//! opens later.

use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use re_sdk_types::archetypes::{EncodedImage, Image, LineStrips3D, Points3D, Scalars, TextLog};
use re_sdk_types::components::Color;
use recorder::{ControlSource, EpisodeReader};
use rig::{ArmSide, CameraFrame, FramePixels, RigCommand, RigState};

/// Where a Rerun viewer listens by default.
pub const VIEWER_ADDRESS: &str = "127.0.0.1:9876";

/// [`VIEWER_ADDRESS`], parsed.
pub fn default_viewer() -> SocketAddr {
    VIEWER_ADDRESS.parse().expect("a valid address")
}

/// The timeline everything is logged on: seconds of rig time.
const TIMELINE: &str = "rig_time";

/// Arm colours in the viewer, as in the window (left blue, right orange), at opacity `alpha`.
fn arm_color(side: ArmSide, alpha: u8) -> Color {
    let [r, g, b] = match side {
        ArmSide::Left => [80, 160, 255],
        ArmSide::Right => [255, 150, 60],
    };
    Color::from_unmultiplied_rgba(r, g, b, alpha)
}

/// A recording stream into a viewer or a file, with the rig's vocabulary.
pub struct RigStream {
    rec: re_sdk::RecordingStream,
    /// Who commanded at the last logged tick, so only changes become log lines.
    last_control: Option<ControlSource>,
}

impl RigStream {
    /// Connects to the viewer at `address`, starting one there when none listens.
    pub fn connect(name: &str, address: SocketAddr) -> Result<Self> {
        crate::rerun_viewer::ensure_listening(address)?;
        Self::connect_to(name, address)
    }

    /// Connects to the viewer at `address`; fails at once when none listens (the SDK would
    /// otherwise buffer silently until one appears).
    pub fn connect_to(name: &str, address: SocketAddr) -> Result<Self> {
        if !crate::rerun_viewer::listening(address) {
            bail!("no Rerun viewer listens on {address}");
        }
        let rec = re_sdk::RecordingStreamBuilder::new("crease")
            .recording_name(name)
            .connect_grpc_opts(format!("rerun+http://{address}/proxy"))
            .context("connecting to the Rerun viewer")?;
        Ok(RigStream {
            rec,
            last_control: None,
        })
    }

    /// Writes an `.rrd` file instead (`rerun FILE` opens it).
    pub fn to_file(name: &str, path: &Path) -> Result<Self> {
        let rec = re_sdk::RecordingStreamBuilder::new("crease")
            .recording_name(name)
            .save(path)
            .with_context(|| format!("creating {}", path.display()))?;
        Ok(RigStream {
            rec,
            last_control: None,
        })
    }

    fn at(&self, time_ns: u64) {
        self.rec.set_duration_secs(TIMELINE, time_ns as f64 * 1e-9);
    }

    /// One control tick: measured effector positions and grippers, commanded targets, who
    /// commands (a log line when it changes) and the policy's predicted targets.
    pub fn log_tick(
        &mut self,
        state: &RigState,
        command: &RigCommand,
        control: ControlSource,
        chunk: &[RigCommand],
    ) -> Result<()> {
        self.at(state.time_ns);
        for side in ArmSide::BOTH {
            let arm = state.arms.get(side);
            let target = command.arms.get(side);
            let color = arm_color(side, 255);
            self.rec.log(
                format!("rig/{side}/effector"),
                &Points3D::new([position(arm.pose.position)])
                    .with_radii([0.012])
                    .with_colors([color]),
            )?;
            self.rec.log(
                format!("rig/{side}/target"),
                &Points3D::new([position(target.target.position)])
                    .with_radii([0.02])
                    .with_colors([arm_color(side, 120)]),
            )?;
            self.rec
                .log(format!("gripper/{side}"), &Scalars::single(arm.gripper))?;
            if !chunk.is_empty() {
                let path: Vec<[f32; 3]> = chunk
                    .iter()
                    .map(|c| position(c.arms.get(side).target.position))
                    .collect();
                self.rec.log(
                    format!("policy/chunk/{side}"),
                    &LineStrips3D::new([path]).with_colors([color]),
                )?;
            }
        }
        if self.last_control != Some(control) {
            self.rec.log(
                "control",
                &TextLog::new(format!("{} in control", control.as_str())),
            )?;
            self.last_control = Some(control);
        }
        Ok(())
    }

    /// One camera frame at its capture time.
    pub fn log_frame(&self, frame: &CameraFrame) -> Result<()> {
        self.at(frame.capture_ns);
        let entity = format!("camera/{}", frame.camera);
        match &frame.pixels {
            FramePixels::Rgb8(rgb) => self.rec.log(
                entity,
                &Image::from_rgb24(rgb.clone(), [frame.width, frame.height]),
            )?,
            FramePixels::Jpeg(jpeg) => self
                .rec
                .log(entity, &EncodedImage::from_file_contents(jpeg.clone()))?,
        }
        Ok(())
    }

    /// A note on the timeline (a takeover boundary, an episode log line).
    pub fn log_text(&self, time_ns: u64, entity: &str, text: &str) -> Result<()> {
        self.at(time_ns);
        self.rec.log(entity, &TextLog::new(text))?;
        Ok(())
    }

    /// Sends what is buffered and waits for it, up to a few seconds.
    pub fn flush(&self) -> Result<()> {
        self.rec
            .flush_with_timeout(Duration::from_secs(5))
            .context("flushing the Rerun stream")
    }
}

/// Sends a recorded episode: every camera frame (still JPEG), the arm states with the targets
/// and control source in force at each, the takeover segments and the episode's log lines.
/// `progress` gets the fraction done.
pub fn log_episode(
    stream: &mut RigStream,
    reader: &EpisodeReader,
    progress: &mut dyn FnMut(f64),
) -> Result<()> {
    let frames: Vec<_> = reader
        .cameras()
        .iter()
        .flat_map(|camera| reader.frames(camera).iter())
        .collect();
    let total = (frames.len() + reader.states().len()).max(1) as f64;
    for (k, frame) in frames.iter().enumerate() {
        stream
            .rec
            .set_duration_secs(TIMELINE, frame.capture_ns as f64 * 1e-9);
        stream.rec.log(
            format!("camera/{}", frame.camera),
            &EncodedImage::from_file_contents(frame.jpeg.clone()),
        )?;
        if k % 100 == 0 {
            progress(k as f64 / total);
        }
    }
    for (k, state) in reader.states().iter().enumerate() {
        let command = reader
            .command_at(state.time_ns)
            .copied()
            .unwrap_or_else(|| RigCommand::hold(state));
        let control = latest_source(reader.control_sources(), state.time_ns);
        stream.log_tick(state, &command, control, &[])?;
        if k % 100 == 0 {
            progress((frames.len() + k) as f64 / total);
        }
    }
    for segment in reader.takeovers() {
        stream.log_text(
            segment.start_ns,
            "takeover",
            &format!("takeover starts: {}", segment.start),
        )?;
        if let Some(end) = segment.end_ns {
            let reason = segment
                .end
                .as_ref()
                .map_or("ended".into(), ToString::to_string);
            stream.log_text(end, "takeover", &format!("takeover ends: {reason}"))?;
        }
    }
    for (time_ns, line) in reader.logs() {
        stream.log_text(*time_ns, "log", line)?;
    }
    progress(1.0);
    stream.flush()
}

/// The commanding source at `time_ns` (holding before the first).
fn latest_source(sources: &[(u64, ControlSource)], time_ns: u64) -> ControlSource {
    let index = sources.partition_point(|(t, _)| *t <= time_ns);
    index
        .checked_sub(1)
        .map_or(ControlSource::Hold, |i| sources[i].1)
}

fn position(p: [f64; 3]) -> [f32; 3] {
    p.map(|v| v as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_live_tick_and_a_frame_land_in_an_rrd_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("live.rrd");
        let mut stream = RigStream::to_file("test", &path).unwrap();
        let state = RigState::default();
        let command = RigCommand::hold(&state);
        stream
            .log_tick(&state, &command, ControlSource::Policy, &[command, command])
            .unwrap();
        let frame = CameraFrame::rgb("birdseye", 5, 4, 4, vec![200; 48]);
        stream.log_frame(&frame).unwrap();
        stream.flush().unwrap();
        drop(stream);
        let bytes = std::fs::read(&path).unwrap();
        // An .rrd file starts with Rerun's magic and holds the logged image bytes.
        assert_eq!(&bytes[..4], b"RRF2", "{:?}", &bytes[..8.min(bytes.len())]);
        assert!(bytes.len() > 48, "{} bytes", bytes.len());
    }

    #[test]
    fn without_a_viewer_connecting_says_how_to_start_one() {
        // A port nobody listens on: bound, then released.
        let address = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap();
        let error = RigStream::connect_to("test", address)
            .err()
            .unwrap()
            .to_string();
        assert!(
            error.contains(&format!("no Rerun viewer listens on {address}")),
            "{error}"
        );
    }
}
