//! Every key the window answers to, in one table: the keyboard teleop's (the teleop crate's
//! bindings), the recording and annotation keys and the window's own. The key help (`?`) shows
//! it, and a test keeps any two of them from sharing a key.

use eframe::egui::{self, Key, RichText};
use teleop::keyboard::{Key as TeleopKey, KeyBindings};

use super::annotate::{LOSE_FROM_KEY, LOSE_KEY, PLAY_KEY, RETRACT_KEY, UNDO_KEY, WIN_KEY};
use super::app::{CLEAR_ESTOP_KEY, ESTOP_KEY};
use super::record::{DISCARD_KEY, NEXT_KEY, START_KEY, STOP_KEY};

/// Opens and closes the key help.
pub const HELP_KEY: Key = Key::Questionmark;

/// One key and what it does where.
#[derive(Debug, Clone, PartialEq)]
pub struct Binding {
    /// The key as its cap reads (`W`, `Space`, `Escape`).
    pub key: String,
    pub action: &'static str,
    /// Where it works: `everywhere`, or the tab and mode.
    pub area: &'static str,
}

/// Every binding of the window.
pub fn all() -> Vec<Binding> {
    let everywhere = [
        (ESTOP_KEY, "e-stop (latches)"),
        (CLEAR_ESTOP_KEY, "clear the e-stop or fault"),
        (HELP_KEY, "this key help"),
    ];
    let record = [
        (START_KEY, "start recording"),
        (STOP_KEY, "stop and keep the take"),
        (DISCARD_KEY, "discard the take and record it again"),
        (NEXT_KEY, "next episode (a fresh garment)"),
    ];
    let annotate = [
        (WIN_KEY, "label win (yes: folded the preferred way)"),
        (LOSE_KEY, "label lose"),
        (LOSE_FROM_KEY, "label lose from the playhead on"),
        (RETRACT_KEY, "retract the label (the history keeps it)"),
        (UNDO_KEY, "undo the last label"),
        (PLAY_KEY, "play or pause"),
    ];
    let window = |area, keys: &[(Key, &'static str)]| {
        keys.iter()
            .map(move |&(key, action)| Binding {
                key: key.name().to_string(),
                action,
                area,
            })
            .collect::<Vec<_>>()
    };
    let mut bindings = window("everywhere", &everywhere);
    bindings.extend(teleop_bindings());
    bindings.extend(window("Record tab", &record));
    bindings.extend(window("Annotate tab", &annotate));
    bindings
}

/// The keyboard teleop's keys (its e-stop keys are the window's, listed once).
fn teleop_bindings() -> Vec<Binding> {
    let keys = KeyBindings::default();
    let teleop = |key: TeleopKey, action| Binding {
        key: cap(key),
        action,
        area: "keyboard teleop and rollouts",
    };
    vec![
        teleop(keys.plus_x, "move right (+x)"),
        teleop(keys.minus_x, "move left (-x)"),
        teleop(keys.plus_y, "move away (+y)"),
        teleop(keys.minus_y, "move nearer (-y)"),
        teleop(keys.plus_z, "move up (+z)"),
        teleop(keys.minus_z, "move down (-z)"),
        teleop(keys.yaw_left, "turn left"),
        teleop(keys.yaw_right, "turn right"),
        teleop(keys.close_gripper, "hold: close the gripper"),
        teleop(keys.takeover, "hold: take over from the policy"),
        teleop(keys.switch_arm, "switch the driven arm"),
    ]
}

/// A teleop key as egui names the same key.
fn cap(key: TeleopKey) -> String {
    match key {
        TeleopKey::Char(c) => c.to_ascii_uppercase().to_string(),
        TeleopKey::Space => Key::Space.name().into(),
        TeleopKey::Escape => Key::Escape.name().into(),
        TeleopKey::Enter => Key::Enter.name().into(),
        TeleopKey::Tab => Key::Tab.name().into(),
        TeleopKey::Up => Key::ArrowUp.name().into(),
        TeleopKey::Down => Key::ArrowDown.name().into(),
        TeleopKey::Left => Key::ArrowLeft.name().into(),
        TeleopKey::Right => Key::ArrowRight.name().into(),
        TeleopKey::PageUp => Key::PageUp.name().into(),
        TeleopKey::PageDown => Key::PageDown.name().into(),
        TeleopKey::F(n) => format!("F{n}"),
    }
}

/// Whether the help key was pressed (`?` arrives as text on some keyboards, as a key on others).
pub fn help_pressed(ctx: &egui::Context) -> bool {
    !ctx.egui_wants_keyboard_input()
        && ctx.input(|i| {
            i.key_pressed(HELP_KEY)
                || i.events
                    .iter()
                    .any(|e| matches!(e, egui::Event::Text(text) if text == "?"))
        })
}

/// The key help window, while `open`.
pub fn help_window(ctx: &egui::Context, open: &mut bool) {
    egui::Window::new("Keys")
        .open(open)
        .collapsible(false)
        .resizable(false)
        .show(ctx, |ui| {
            egui::Grid::new("keys").striped(true).show(ui, |ui| {
                for heading in ["key", "does", "where"] {
                    ui.label(RichText::new(heading).strong());
                }
                ui.end_row();
                for binding in all() {
                    ui.label(RichText::new(&binding.key).monospace());
                    ui.label(binding.action);
                    ui.label(binding.area);
                    ui.end_row();
                }
            });
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_two_bindings_share_a_key() {
        let bindings = all();
        for (i, a) in bindings.iter().enumerate() {
            for b in &bindings[i + 1..] {
                assert_ne!(a.key, b.key, "{a:?} and {b:?}");
            }
        }
        // The teleop's keys, as the window hands them to it, are the ones listed.
        assert!(
            bindings
                .iter()
                .any(|b| b.key == "W" && b.action.starts_with("move away"))
        );
    }
}
