//! End-effector poses and the left/right pairing of a bimanual rig.

use serde::{Deserialize, Serialize};

/// Which of the two arms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ArmSide {
    Left,
    Right,
}

impl ArmSide {
    /// Both sides, left first: the order of every per-arm vector in crease.
    pub const BOTH: [ArmSide; 2] = [ArmSide::Left, ArmSide::Right];

    /// `"left"` or `"right"`.
    pub fn name(self) -> &'static str {
        match self {
            ArmSide::Left => "left",
            ArmSide::Right => "right",
        }
    }

    /// The index of this side in left-first vectors.
    pub fn index(self) -> usize {
        match self {
            ArmSide::Left => 0,
            ArmSide::Right => 1,
        }
    }
}

impl std::fmt::Display for ArmSide {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One value per arm.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PerArm<T> {
    pub left: T,
    pub right: T,
}

impl<T> PerArm<T> {
    /// The same value for both arms.
    pub fn both(value: T) -> Self
    where
        T: Clone,
    {
        PerArm {
            left: value.clone(),
            right: value,
        }
    }

    /// The value for one side.
    pub fn get(&self, side: ArmSide) -> &T {
        match side {
            ArmSide::Left => &self.left,
            ArmSide::Right => &self.right,
        }
    }

    /// The value for one side, mutably.
    pub fn get_mut(&mut self, side: ArmSide) -> &mut T {
        match side {
            ArmSide::Left => &mut self.left,
            ArmSide::Right => &mut self.right,
        }
    }

    /// Applies `f` to both values, keeping the pairing.
    pub fn map<U>(&self, mut f: impl FnMut(ArmSide, &T) -> U) -> PerArm<U> {
        PerArm {
            left: f(ArmSide::Left, &self.left),
            right: f(ArmSide::Right, &self.right),
        }
    }

    /// `(side, value)` pairs, left first.
    pub fn iter(&self) -> impl Iterator<Item = (ArmSide, &T)> {
        [(ArmSide::Left, &self.left), (ArmSide::Right, &self.right)].into_iter()
    }
}

/// An end-effector pose in the rig's base frame: a position in metres and a yaw about the
/// vertical axis in radians. The grippers of the rig point straight down, so yaw is the only
/// rotation a folding action needs (as in the paper's 10-D action space).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct EePose {
    /// x, y, z in metres.
    pub position: [f64; 3],
    /// Rotation about +z in radians.
    pub yaw: f64,
}

impl EePose {
    /// A pose from its position and yaw.
    pub fn new(x: f64, y: f64, z: f64, yaw: f64) -> Self {
        EePose {
            position: [x, y, z],
            yaw,
        }
    }

    /// Whether every number is finite.
    pub fn is_finite(&self) -> bool {
        self.position.iter().all(|v| v.is_finite()) && self.yaw.is_finite()
    }

    /// Euclidean distance between the two positions.
    pub fn distance(&self, other: &EePose) -> f64 {
        let d = sub(self.position, other.position);
        norm(d)
    }
}

/// `a - b` for 3-vectors.
pub fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Euclidean length of a 3-vector.
pub fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// The signed smallest angle from `from` to `to`, in (-pi, pi].
pub fn angle_difference(to: f64, from: f64) -> f64 {
    let d = (to - from).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI {
        d - std::f64::consts::TAU
    } else {
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_difference_wraps_to_the_short_way_round() {
        let d = angle_difference(-3.1, 3.1);
        assert!((d - (std::f64::consts::TAU - 6.2)).abs() < 1e-12, "{d}");
        assert!((angle_difference(0.5, 0.2) - 0.3).abs() < 1e-12);
    }

    #[test]
    fn per_arm_indexes_left_first() {
        let mut pair = PerArm { left: 1, right: 2 };
        *pair.get_mut(ArmSide::Right) += 10;
        let seen: Vec<_> = pair.iter().map(|(side, v)| (side.index(), *v)).collect();
        assert_eq!(seen, vec![(0, 1), (1, 12)]);
    }
}
