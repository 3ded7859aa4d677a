//! Which controller-to-robot calibration a headset drives a rig with.

use drivers::RigChoice;
use teleop::calibration::Calibration;

/// The calibration to drive `choice` with: one measured in the window, else the
/// `[calibration]` table of a hardware rig's file (as `crease teleop calibrate` writes it), else
/// the default that matches an operator at the table's front edge.
pub fn for_rig(choice: &RigChoice, measured: Option<Calibration>) -> Calibration {
    match (measured, choice) {
        (Some(calibration), _) => calibration,
        (None, RigChoice::Hardware { config, .. }) => Calibration::load(config).unwrap_or_default(),
        (None, RigChoice::Simulated { .. }) => Calibration::default(),
    }
}
