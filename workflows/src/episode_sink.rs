//! The adapter that makes a recorder episode the control loop's tick sink, for every loop that
//! records (`crease teleop`, `crease rollout`, the window).

use std::sync::{Arc, Mutex};

use recorder::EpisodeWriter;
use recorder::schema::proto::ControllerInput;
use rig::TakeoverEnd;
use teleop::arbiter::SourceError;
use teleop::control::{TickRecord, TickSink};
use teleop::quest::{HandState, HeadsetState};
use teleop::slot::LatestSlot;
use teleop::takeover::{TakeoverEvent, TakeoverSegment};

/// A recorder episode as the control loop's tick sink: state, command and commanding source
/// every tick, camera frames and landmarks as they arrive, takeover boundaries, and hardware
/// faults as error lines of the episode's log. Times are the rig clock's.
/// The writer stays shared so the caller can finish it into its dataset after the loop.
pub struct EpisodeSink {
    writer: Arc<Mutex<Option<EpisodeWriter>>>,
    last_ns: u64,
    /// The headset whose raw input is recorded, if one drives.
    headset: HeadsetTap,
    /// The headset slot and the version last written to `/teleop/input`.
    seen: Option<(Arc<LatestSlot<HeadsetState>>, u64)>,
}

/// The headset an episode sink records raw input from, shared so that whoever links a headset
/// (a session, when its endpoint starts) points the sink at it.
pub type HeadsetTap = Arc<Mutex<Option<Arc<LatestSlot<HeadsetState>>>>>;

impl EpisodeSink {
    /// Records into the writer in `writer` (left in place for the caller to finish).
    pub fn new(writer: Arc<Mutex<Option<EpisodeWriter>>>) -> Self {
        EpisodeSink {
            writer,
            last_ns: 0,
            headset: HeadsetTap::default(),
            seen: None,
        }
    }

    /// Also records the raw controller input of the headset in `headset` on every tick it
    /// changed, so an episode keeps what the demonstrator's hands did, not only the filtered
    /// commands.
    pub fn with_headset(mut self, headset: HeadsetTap) -> Self {
        self.headset = headset;
        self
    }

    /// The headset's controllers as recorded, if the slot changed since the last tick.
    fn new_teleop_input(&mut self) -> Option<Vec<ControllerInput>> {
        let slot = self
            .headset
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()?;
        let (headset, version) = slot.get();
        let unchanged = (self.seen.as_ref())
            .is_some_and(|(seen, at)| Arc::ptr_eq(seen, &slot) && *at == version);
        if unchanged {
            return None;
        }
        self.seen = Some((slot, version));
        headset.client?;
        Some(
            rig::ArmSide::BOTH
                .into_iter()
                .map(|hand| controller_input(hand, headset.hands.get(hand)))
                .collect(),
        )
    }
}

/// One controller as the recorder's `/teleop/input` stores it (the app's frame, untransformed).
fn controller_input(hand: rig::ArmSide, state: &HandState) -> ControllerInput {
    let inputs = &state.inputs;
    let (position, orientation) = state.pose.map_or(([0.0; 3], [0.0, 0.0, 0.0, 1.0]), |p| {
        (p.position, p.orientation)
    });
    let pressed = [
        (inputs.button_upper, "upper"),
        (inputs.button_lower, "lower"),
    ];
    ControllerInput {
        hand: hand.name().into(),
        tracked: state.pose.is_some(),
        x: position[0],
        y: position[1],
        z: position[2],
        qx: orientation[0],
        qy: orientation[1],
        qz: orientation[2],
        qw: orientation[3],
        trigger: inputs.press_index,
        grip: inputs.press_middle,
        thumbstick_x: inputs.thumb_stick_horizontal,
        thumbstick_y: inputs.thumb_stick_vertical,
        pressed_buttons: pressed
            .into_iter()
            .filter(|(down, _)| *down)
            .map(|(_, name)| name.to_string())
            .collect(),
    }
}

impl TickSink for EpisodeSink {
    fn record(&mut self, tick: &TickRecord<'_>) -> Result<(), SourceError> {
        let teleop_input = self.new_teleop_input();
        let mut guard = self.writer.lock().unwrap_or_else(|e| e.into_inner());
        let Some(writer) = guard.as_mut() else {
            return Ok(());
        };
        let time = tick.state.time_ns;
        self.last_ns = time;
        let source = tick.controller;
        let result = (|| -> recorder::Result<()> {
            match tick.event {
                Some(TakeoverEvent::Started(segment)) => {
                    writer.begin_takeover(time, &segment.start())?;
                }
                Some(TakeoverEvent::Ended(segment)) => {
                    let by = segment.by.clone();
                    writer.end_takeover(time, &TakeoverEnd::HandedBack { by })?
                }
                None => {}
            }
            for fault in tick.new_faults {
                let line = format!("hardware fault: {fault}");
                writer.log(time, recorder::LogLevel::Error, &line)?;
            }
            if let Some(controllers) = &teleop_input {
                writer.record_teleop_input(time, controllers)?;
            }
            writer.record_state(tick.state)?;
            writer.record_command(time, tick.command)?;
            writer.record_control(time, source)?;
            for frame in tick.new_frames {
                writer.record_frame(frame)?;
            }
            if !tick.new_landmarks.is_empty() {
                writer.record_landmarks(time, tick.new_landmarks)?;
            }
            Ok(())
        })();
        result.map_err(Into::into)
    }

    fn finish(&mut self, _segments: &[TakeoverSegment]) -> Result<(), SourceError> {
        let mut guard = self.writer.lock().unwrap_or_else(|e| e.into_inner());
        match guard.as_mut() {
            Some(writer) => close_open_takeover(writer, self.last_ns, TakeoverEnd::EpisodeEnded)
                .map_err(Into::into),
            None => Ok(()),
        }
    }
}

/// Ends the episode's open takeover segment, if one is open, at `time_ns`.
pub fn close_open_takeover(
    writer: &mut EpisodeWriter,
    time_ns: u64,
    why: TakeoverEnd,
) -> recorder::Result<()> {
    if writer
        .takeovers()
        .last()
        .is_some_and(|s| s.end_ns.is_none())
    {
        writer.end_takeover(time_ns, &why)?;
    }
    Ok(())
}
