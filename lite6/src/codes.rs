//! What the controller's error and warning codes mean (the vendor's `x_code.py` and support
//! articles), so a fault is shown with its code and meaning, not a bare number.

/// A controller error code (shown as `C<code>` by the vendor's tools).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ErrorCode(pub u8);

/// A controller warning code.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WarningCode(pub u8);

impl ErrorCode {
    /// What the code means, in words.
    pub fn meaning(self) -> &'static str {
        match self.0 {
            1 => "the emergency stop button is pressed (release it, then clear)",
            2 => "the emergency stop input of the control box is active",
            10..=17 => "a joint servo reported an error (usually cleared only by power-cycling)",
            19 | 28 => "the end effector does not answer",
            21 => "kinematics error",
            22 => "self-collision",
            23 => "a joint is at its limit",
            24 => "speed limit exceeded, or a singularity",
            31 => "collision detected (current above the model: payload, speed or sensitivity)",
            35 => "the safety boundary was crossed",
            60 => "servo motion exceeded the linear speed limit",
            _ => "a controller error crease has no description for (see the vendor's manual)",
        }
    }
}

impl WarningCode {
    /// What the code means, in words.
    pub fn meaning(self) -> &'static str {
        match self.0 {
            11 => "the command queue is full",
            12 => "a command had a bad parameter",
            13 => "unknown command",
            14 => "no kinematic solution for the target",
            _ => "a controller warning crease has no description for",
        }
    }
}

impl std::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "C{}: {}", self.0, self.meaning())
    }
}

impl std::fmt::Display for WarningCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "W{}: {}", self.0, self.meaning())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_read_with_their_meaning() {
        assert_eq!(
            ErrorCode(31).to_string(),
            "C31: collision detected (current above the model: payload, speed or sensitivity)"
        );
        assert!(ErrorCode(24).to_string().contains("speed limit"));
        assert!(ErrorCode(23).meaning().contains("limit"));
        assert!(ErrorCode(1).meaning().contains("emergency stop"));
        assert!(ErrorCode(99).to_string().starts_with("C99: "));
        assert_eq!(
            WarningCode(11).to_string(),
            "W11: the command queue is full"
        );
    }
}
