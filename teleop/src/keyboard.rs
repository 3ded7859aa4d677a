//! Keyboard and mouse teleop of one arm at a time, for people without a headset. The GUI feeds
//! key and mouse events; the control loop reads a command each tick. Holding any motion key (or
//! the takeover key, to which a foot pedal can be mapped) engages; releasing all of them holds.
//! Escape latches the e-stop, Enter clears it.

use std::collections::HashSet;

use serde::{Deserialize, Serialize};

use rig::{ArmSide, RigCommand};

/// A key, named the way a GUI toolkit names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Key {
    /// A letter or digit, lower case.
    Char(char),
    Space,
    Escape,
    Enter,
    Tab,
    Up,
    Down,
    Left,
    Right,
    PageUp,
    PageDown,
    /// A function key, as foot pedals often send (F13 and up).
    F(u8),
}

/// Which key does what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyBindings {
    pub plus_x: Key,
    pub minus_x: Key,
    pub plus_y: Key,
    pub minus_y: Key,
    pub plus_z: Key,
    pub minus_z: Key,
    pub yaw_left: Key,
    pub yaw_right: Key,
    /// Held: the gripper closes; released: it opens.
    pub close_gripper: Key,
    /// Held: the operator takes control without moving (a foot pedal maps here).
    pub takeover: Key,
    /// Switches the driven arm.
    pub switch_arm: Key,
    /// Latches the e-stop.
    pub estop: Key,
    /// Clears a latched e-stop.
    pub clear_estop: Key,
}

impl Default for KeyBindings {
    /// D/A for +x/-x, W/S for +y/-y (away from / towards the operator), R/F for up/down,
    /// Q/E for yaw, G to close the gripper, Space to take over, Tab to switch arm.
    fn default() -> Self {
        KeyBindings {
            plus_x: Key::Char('d'),
            minus_x: Key::Char('a'),
            plus_y: Key::Char('w'),
            minus_y: Key::Char('s'),
            plus_z: Key::Char('r'),
            minus_z: Key::Char('f'),
            yaw_left: Key::Char('q'),
            yaw_right: Key::Char('e'),
            close_gripper: Key::Char('g'),
            takeover: Key::Space,
            switch_arm: Key::Tab,
            estop: Key::Escape,
            clear_estop: Key::Enter,
        }
    }
}

/// A request for the safety filter that came from the keyboard.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SafetyRequest {
    EngageEStop,
    ClearEStop,
}

/// The keyboard operator's state.
#[derive(Debug, Clone)]
pub struct KeyboardTeleop {
    bindings: KeyBindings,
    held: HashSet<Key>,
    arm: ArmSide,
    /// End-effector speed while a motion key is held, m/s.
    pub speed: f64,
    /// Yaw rate while a yaw key is held, rad/s.
    pub yaw_rate: f64,
    /// Metres of table per pixel of mouse drag.
    pub metres_per_pixel: f64,
    drag: [f64; 2],
    requests: Vec<SafetyRequest>,
}

impl KeyboardTeleop {
    /// Keyboard teleop driving the right arm first.
    pub fn new(bindings: KeyBindings) -> Self {
        KeyboardTeleop {
            bindings,
            held: HashSet::new(),
            arm: ArmSide::Right,
            speed: 0.1,
            yaw_rate: 0.5,
            metres_per_pixel: 0.0005,
            drag: [0.0; 2],
            requests: Vec::new(),
        }
    }

    /// The arm being driven.
    pub fn arm(&self) -> ArmSide {
        self.arm
    }

    /// A key went down.
    pub fn key_down(&mut self, key: Key) {
        let b = &self.bindings;
        if key == b.estop {
            self.requests.push(SafetyRequest::EngageEStop);
        } else if key == b.clear_estop {
            self.requests.push(SafetyRequest::ClearEStop);
        } else if key == b.switch_arm && !self.held.contains(&key) {
            self.arm = match self.arm {
                ArmSide::Left => ArmSide::Right,
                ArmSide::Right => ArmSide::Left,
            };
        }
        self.held.insert(key);
    }

    /// A key went up.
    pub fn key_up(&mut self, key: Key) {
        self.held.remove(&key);
    }

    /// The mouse was dragged by this many pixels (right, down) on the bird's-eye view: the arm
    /// moves in the table plane, right is +x and up the screen is +y.
    pub fn mouse_drag(&mut self, dx_px: f64, dy_px: f64) {
        if dx_px.is_finite() && dy_px.is_finite() {
            self.drag[0] += dx_px * self.metres_per_pixel;
            self.drag[1] -= dy_px * self.metres_per_pixel;
        }
    }

    /// Forgets the keys held and the mouse drag, so that only a fresh press moves an arm.
    pub fn release_all(&mut self) {
        self.held.clear();
        self.drag = [0.0; 2];
    }

    /// E-stop requests since the last call.
    pub fn take_requests(&mut self) -> Vec<SafetyRequest> {
        std::mem::take(&mut self.requests)
    }

    /// Whether the operator is engaged: a motion, gripper or takeover key is held, or the mouse
    /// moved since the last tick.
    pub fn engaged(&self) -> bool {
        let b = &self.bindings;
        let keys = [
            b.plus_x,
            b.minus_x,
            b.plus_y,
            b.minus_y,
            b.plus_z,
            b.minus_z,
            b.yaw_left,
            b.yaw_right,
            b.close_gripper,
            b.takeover,
        ];
        keys.iter().any(|k| self.held.contains(k)) || self.drag != [0.0; 2]
    }

    /// The command for a tick of `dt_s` seconds, starting from what is commanded now. Only the
    /// driven arm moves; the other holds.
    pub fn command(&mut self, commanded: &RigCommand, dt_s: f64) -> RigCommand {
        let b = &self.bindings;
        let axis = |plus: Key, minus: Key| {
            f64::from(u8::from(self.held.contains(&plus)))
                - f64::from(u8::from(self.held.contains(&minus)))
        };
        let velocity = [
            axis(b.plus_x, b.minus_x),
            axis(b.plus_y, b.minus_y),
            axis(b.plus_z, b.minus_z),
        ];
        let yaw = axis(b.yaw_left, b.yaw_right);
        let close = self.held.contains(&b.close_gripper);
        let mut command = *commanded;
        let arm = command.arms.get_mut(self.arm);
        for (p, v) in arm.target.position.iter_mut().zip(velocity) {
            *p += v * self.speed * dt_s;
        }
        arm.target.position[0] += self.drag[0];
        arm.target.position[1] += self.drag[1];
        arm.target.yaw += yaw * self.yaw_rate * dt_s;
        arm.gripper = if close { 0.0 } else { 1.0 };
        self.drag = [0.0; 2];
        command
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rig::EePose;

    #[test]
    fn held_keys_move_the_driven_arm_and_tab_switches_arms() {
        let mut keyboard = KeyboardTeleop::new(KeyBindings::default());
        let mut commanded = RigCommand::default();
        commanded.arms.right.target = EePose::new(0.2, 0.0, 0.1, 0.0);
        assert!(!keyboard.engaged());
        keyboard.key_down(Key::Char('w'));
        keyboard.key_down(Key::Char('g'));
        assert!(keyboard.engaged());
        let next = keyboard.command(&commanded, 0.5);
        assert!((next.arms.right.target.position[1] - 0.05).abs() < 1e-12);
        assert_eq!(next.arms.right.gripper, 0.0);
        assert_eq!(next.arms.left, commanded.arms.left);
        keyboard.key_up(Key::Char('w'));
        keyboard.key_up(Key::Char('g'));
        assert!(!keyboard.engaged());
        keyboard.key_down(Key::Tab);
        keyboard.key_down(Key::Tab);
        assert_eq!(
            keyboard.arm(),
            ArmSide::Left,
            "a held key does not repeat the switch"
        );
        keyboard.mouse_drag(100.0, 0.0);
        assert!(keyboard.engaged());
        let dragged = keyboard.command(&commanded, 0.02);
        assert!((dragged.arms.left.target.position[0] - 0.05).abs() < 1e-12);
        assert!(!keyboard.engaged(), "a drag lasts one tick");
    }

    #[test]
    fn escape_and_enter_request_estop_and_clear() {
        let mut keyboard = KeyboardTeleop::new(KeyBindings::default());
        keyboard.key_down(Key::Escape);
        keyboard.key_up(Key::Escape);
        keyboard.key_down(Key::Enter);
        assert_eq!(
            keyboard.take_requests(),
            vec![SafetyRequest::EngageEStop, SafetyRequest::ClearEStop]
        );
        assert!(keyboard.take_requests().is_empty());
    }
}
