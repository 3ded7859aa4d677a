//! The mapping from the controller's frame (the app's: Unity, Y up, left-handed) to the robot's
//! base frame (x right, y away from the operator, z up, right-handed): an orthogonal matrix
//! (a reflection, since the handedness differs) and a motion scale. Users report conflicting
//! axis conventions, so it is measured by a short guided procedure, not assumed, and saved in
//! the rig configuration file and every episode.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::clutch::ClutchConfig;
use crate::quest::{ControllerPose, HandState};

/// Controller frame -> robot base frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Rows are the robot's x, y, z axes written in controller coordinates, so
    /// `robot = rotation * controller`. Orthogonal; determinant -1 for a left-handed controller.
    pub rotation: [[f64; 3]; 3],
    /// Robot metres per controller metre (below 1 for finer motion).
    pub scale: f64,
}

impl Default for Calibration {
    /// An operator facing the rig from its front edge: controller right (+x) is robot +x,
    /// controller forward (+z) is robot +y, controller up (+y) is robot +z.
    fn default() -> Self {
        Calibration {
            rotation: [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]],
            scale: 1.0,
        }
    }
}

/// A calibration that cannot be used or stored, naming why.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("{path}: {detail}")]
    File { path: String, detail: String },
    #[error("the {axis} move was only {length_m:.3} m; move at least {MIN_MOVE_M} m")]
    MoveTooShort { axis: &'static str, length_m: f64 },
    #[error("the +x and +y moves are {angle_deg:.0} degrees apart; they should be about 90")]
    NotPerpendicular { angle_deg: f64 },
    #[error("calibration is invalid: {0}")]
    Invalid(String),
}

/// The shortest move the procedure accepts.
pub const MIN_MOVE_M: f64 = 0.05;
/// How far from perpendicular the two moves may be.
pub const MAX_SKEW_DEG: f64 = 30.0;

impl Calibration {
    /// A controller displacement in robot coordinates, scaled.
    pub fn map_vector(&self, v: [f64; 3]) -> [f64; 3] {
        let m = mat_vec(&self.rotation, v);
        m.map(|x| x * self.scale)
    }

    /// The rotation about robot +z between two controller orientations (x, y, z, w in the
    /// controller frame): the yaw an arm should turn by when the wrist turns from `from` to `to`.
    pub fn yaw_change(&self, from: [f64; 4], to: [f64; 4]) -> f64 {
        let delta = mat_mul(&quat_to_matrix(to), &transpose(&quat_to_matrix(from)));
        // The same rotation seen in robot coordinates: M * delta * M^T (M orthogonal).
        let robot = mat_mul(&mat_mul(&self.rotation, &delta), &transpose(&self.rotation));
        robot[1][0].atan2(robot[0][0])
    }

    /// Checks the matrix is orthogonal and the scale positive and finite.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        let product = mat_mul(&self.rotation, &transpose(&self.rotation));
        for (i, row) in product.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let expected = if i == j { 1.0 } else { 0.0 };
                if (v - expected).abs() >= 1e-6 || v.is_nan() {
                    return Err(CalibrationError::Invalid(format!(
                        "rotation is not orthogonal (R R^T [{i}][{j}] = {v})"
                    )));
                }
            }
        }
        if !(self.scale.is_finite() && self.scale > 0.0 && self.scale <= 10.0) {
            return Err(CalibrationError::Invalid(format!(
                "scale {} is not in (0, 10]",
                self.scale
            )));
        }
        Ok(())
    }

    /// Fits the calibration from two guided moves: the controller's displacement while the
    /// operator moved it along robot +x, then along robot +y. The third axis follows from the
    /// controller frame being left-handed. `scale` is kept as given.
    pub fn from_moves(
        along_x: [f64; 3],
        along_y: [f64; 3],
        scale: f64,
    ) -> Result<Calibration, CalibrationError> {
        let (lx, ly) = (norm(along_x), norm(along_y));
        if lx < MIN_MOVE_M || lx.is_nan() {
            return Err(CalibrationError::MoveTooShort {
                axis: "+x",
                length_m: lx,
            });
        }
        if ly < MIN_MOVE_M || ly.is_nan() {
            return Err(CalibrationError::MoveTooShort {
                axis: "+y",
                length_m: ly,
            });
        }
        let a = along_x.map(|v| v / lx);
        let b_raw = along_y.map(|v| v / ly);
        let cos = dot(a, b_raw);
        let angle_deg = cos.clamp(-1.0, 1.0).acos().to_degrees();
        if (angle_deg - 90.0).abs() > MAX_SKEW_DEG {
            return Err(CalibrationError::NotPerpendicular { angle_deg });
        }
        // Gram-Schmidt: keep x exact, make y perpendicular to it.
        let b = [0, 1, 2].map(|i| b_raw[i] - cos * a[i]);
        let b = b.map(|v| v / norm(b));
        // In left-handed coordinates the right-handed z = x cross y is computed as y cross x.
        let c = cross(b, a);
        let calibration = Calibration {
            rotation: [a, b, c],
            scale,
        };
        calibration.validate()?;
        Ok(calibration)
    }

    /// Reads the `[calibration]` table of a rig configuration file (TOML).
    pub fn load(path: &Path) -> Result<Calibration, CalibrationError> {
        let file_error = |detail: String| CalibrationError::File {
            path: path.display().to_string(),
            detail,
        };
        let text = std::fs::read_to_string(path).map_err(|e| file_error(e.to_string()))?;
        let table: toml::Table = toml::from_str(&text).map_err(|e| file_error(e.to_string()))?;
        let value = table
            .get("calibration")
            .ok_or_else(|| file_error("no [calibration] table".into()))?;
        let calibration: Calibration = value
            .clone()
            .try_into()
            .map_err(|e: toml::de::Error| file_error(format!("[calibration]: {e}")))?;
        calibration
            .validate()
            .map_err(|e| file_error(e.to_string()))?;
        Ok(calibration)
    }

    /// Writes this calibration as the `[calibration]` table of a rig configuration file,
    /// keeping the file's other tables; creates the file if needed.
    pub fn save(&self, path: &Path) -> Result<(), CalibrationError> {
        let file_error = |detail: String| CalibrationError::File {
            path: path.display().to_string(),
            detail,
        };
        let mut table: toml::Table = match std::fs::read_to_string(path) {
            Ok(text) => toml::from_str(&text).map_err(|e| file_error(e.to_string()))?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => toml::Table::new(),
            Err(e) => return Err(file_error(e.to_string())),
        };
        let value = toml::Value::try_from(self).map_err(|e| file_error(e.to_string()))?;
        table.insert("calibration".into(), value);
        let text = toml::to_string(&table).map_err(|e| file_error(e.to_string()))?;
        std::fs::write(path, text).map_err(|e| file_error(e.to_string()))
    }
}

/// Where the guided procedure is, for the GUI's prompt.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CalibrationStep {
    /// Hold grip, move the controller along robot +x, release.
    MoveAlongX,
    /// Hold grip, move the controller along robot +y, release.
    MoveAlongY,
    /// Both moves recorded; the result is available.
    Done,
}

impl CalibrationStep {
    /// The instruction to show the operator.
    pub fn prompt(self) -> &'static str {
        match self {
            CalibrationStep::MoveAlongX => {
                "Hold the grip, move the controller about 20 cm to the robot's +x (right), release."
            }
            CalibrationStep::MoveAlongY => {
                "Hold the grip, move the controller about 20 cm along the robot's +y (away from you), release."
            }
            CalibrationStep::Done => "Calibration measured.",
        }
    }
}

/// The guided procedure: two grip-held straight moves, fed one controller sample a tick.
#[derive(Debug, Clone)]
pub struct CalibrationProcedure {
    scale: f64,
    /// The grip as [`CalibrationProcedure::update_hand`] reads it, with the clutch's hysteresis.
    grip_held: bool,
    step: CalibrationStep,
    started_at: Option<[f64; 3]>,
    along_x: Option<[f64; 3]>,
    result: Option<Result<Calibration, String>>,
}

impl CalibrationProcedure {
    /// Starts the procedure; the fitted calibration gets `scale`.
    pub fn new(scale: f64) -> Self {
        CalibrationProcedure {
            scale,
            grip_held: false,
            step: CalibrationStep::MoveAlongX,
            started_at: None,
            along_x: None,
            result: None,
        }
    }

    /// The current step.
    pub fn step(&self) -> CalibrationStep {
        self.step
    }

    /// Feeds one sample of the calibrating hand: its pose and whether its grip is held. A move
    /// that is too short or a pair that is not perpendicular restarts the procedure, with the
    /// reason in [`CalibrationProcedure::last_error`].
    pub fn update(&mut self, pose: Option<&ControllerPose>, grip_held: bool) -> CalibrationStep {
        let Some(pose) = pose else {
            return self.step;
        };
        match (self.started_at, grip_held) {
            (None, true) if self.step != CalibrationStep::Done => {
                self.started_at = Some(pose.position)
            }
            (Some(start), false) => {
                self.started_at = None;
                let moved = [0, 1, 2].map(|i| pose.position[i] - start[i]);
                match self.step {
                    CalibrationStep::MoveAlongX => {
                        if norm(moved) >= MIN_MOVE_M {
                            self.along_x = Some(moved);
                            self.step = CalibrationStep::MoveAlongY;
                        } else {
                            self.result = Some(Err(CalibrationError::MoveTooShort {
                                axis: "+x",
                                length_m: norm(moved),
                            }
                            .to_string()));
                        }
                    }
                    CalibrationStep::MoveAlongY => {
                        let along_x = self.along_x.expect("recorded in the first step");
                        match Calibration::from_moves(along_x, moved, self.scale) {
                            Ok(c) => {
                                self.result = Some(Ok(c));
                                self.step = CalibrationStep::Done;
                            }
                            Err(e) => {
                                self.result = Some(Err(e.to_string()));
                                self.step = CalibrationStep::MoveAlongX;
                            }
                        }
                    }
                    CalibrationStep::Done => {}
                }
            }
            _ => {}
        }
        self.step
    }

    /// Feeds one sample of the calibrating hand as the endpoint reports it; the grip engages
    /// and releases at the clutch's thresholds, so a wavering grip does not end a move.
    pub fn update_hand(&mut self, hand: &HandState, clutch: &ClutchConfig) -> CalibrationStep {
        let grip = hand.inputs.press_middle;
        self.grip_held = if self.grip_held {
            grip >= clutch.release_at
        } else {
            grip > clutch.engage_at
        };
        self.update(hand.pose.as_ref(), self.grip_held)
    }

    /// The fitted calibration, once done.
    pub fn result(&self) -> Option<Calibration> {
        match (&self.result, self.step) {
            (Some(Ok(c)), CalibrationStep::Done) => Some(*c),
            _ => None,
        }
    }

    /// Why the last attempt was refused, if it was.
    pub fn last_error(&self) -> Option<&str> {
        match &self.result {
            Some(Err(e)) => Some(e),
            _ => None,
        }
    }
}

/// The rotation matrix of a unit quaternion (x, y, z, w).
pub fn quat_to_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let [x, y, z, w] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

fn mat_vec(m: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    m.map(|row| dot(row, v))
}

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let bt = transpose(b);
    a.map(|row| bt.map(|col| dot(row, col)))
}

fn transpose(m: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [m[0][i], m[1][i], m[2][i]])
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn norm(v: [f64; 3]) -> f64 {
    dot(v, v).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    fn pose(position: [f64; 3]) -> ControllerPose {
        ControllerPose {
            position,
            orientation: [0.0, 0.0, 0.0, 1.0],
            received: Instant::now(),
        }
    }

    #[test]
    fn the_guided_procedure_recovers_the_default_mapping_from_two_moves() {
        let mut procedure = CalibrationProcedure::new(0.5);
        // Unity: right is +x, forward is +z. Slightly skewed, imperfect hand moves.
        let moves = [
            ([0.0, 1.0, 0.3], [0.2, 1.01, 0.31]),
            ([0.2, 1.0, 0.3], [0.21, 0.99, 0.52]),
        ];
        for (start, end) in moves {
            procedure.update(Some(&pose(start)), true);
            procedure.update(Some(&pose(end)), true);
            procedure.update(Some(&pose(end)), false);
        }
        assert_eq!(procedure.step(), CalibrationStep::Done);
        let fitted = procedure.result().unwrap();
        assert_eq!(fitted.scale, 0.5);
        let robot_up = fitted.map_vector([0.0, 1.0, 0.0]);
        assert!(
            robot_up[2] > 0.49,
            "controller up is robot up: {robot_up:?}"
        );
        let robot_y = fitted.map_vector([0.0, 0.0, 1.0]);
        assert!(
            robot_y[1] > 0.49,
            "forward is away from the operator: {robot_y:?}"
        );
    }

    #[test]
    fn short_or_skewed_moves_are_refused_and_the_procedure_restarts() {
        let mut procedure = CalibrationProcedure::new(1.0);
        procedure.update(Some(&pose([0.0; 3])), true);
        procedure.update(Some(&pose([0.01, 0.0, 0.0])), false);
        assert_eq!(procedure.step(), CalibrationStep::MoveAlongX);
        assert!(procedure.last_error().unwrap().contains("+x"));
        let skewed = Calibration::from_moves([0.2, 0.0, 0.0], [0.2, 0.0, 0.05], 1.0);
        assert!(matches!(
            skewed,
            Err(CalibrationError::NotPerpendicular { .. })
        ));
    }

    #[test]
    fn yaw_about_controller_up_becomes_yaw_about_robot_up() {
        let c = Calibration::default();
        let half = 0.3f64 / 2.0;
        // A rotation of 0.3 rad about Unity +y (up). Unity is left-handed: positive rotation about
        // up turns clockwise seen from above, which is negative yaw in the right-handed robot frame.
        let turned = [0.0, half.sin(), 0.0, half.cos()];
        let yaw = c.yaw_change([0.0, 0.0, 0.0, 1.0], turned);
        assert!((yaw + 0.3).abs() < 1e-9, "{yaw}");
    }

    #[test]
    fn a_calibration_is_saved_into_and_loaded_from_the_rig_configuration() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rig.toml");
        std::fs::write(&path, "name = \"lab\"\n[cameras]\nbirdseye = 0\n").unwrap();
        let c = Calibration::from_moves([0.0, 0.0, 0.2], [-0.2, 0.0, 0.0], 0.8).unwrap();
        c.save(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.contains("name = \"lab\"") && text.contains("[calibration]"),
            "{text}"
        );
        assert_eq!(Calibration::load(&path).unwrap(), c);
        std::fs::write(
            &path,
            "[calibration]\nscale = 1.0\nrotation = [[2.0,0,0],[0,1,0],[0,0,1]]\n",
        )
        .unwrap();
        let error = Calibration::load(&path).unwrap_err().to_string();
        assert!(
            error.contains("rig.toml") && error.contains("orthogonal"),
            "{error}"
        );
    }
}
