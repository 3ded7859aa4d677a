//! Why an operator took control from a policy and how they handed it back, as the loop decides
//! it and as an episode records it. The recorder writes both as one line of text
//! ("grip by headset", "handed back by headset") and parses them back; text that crease did not
//! write that way (older episodes, other tools) is kept as it was.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Why the operator took over.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TakeoverReason {
    /// A controller grip was pressed.
    Grip,
    /// A key (or a foot pedal mapped to one) was pressed.
    Key,
    /// The auto-takeover supervisor saw the policy's progress stall.
    Stalled,
    /// The auto-takeover supervisor saw the policy undo progress or fail a step.
    WentWrong,
}

/// How a takeover segment began.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TakeoverStart {
    /// An operator took over for `reason`; `detail` is what the source saw, if it said.
    Took {
        reason: TakeoverReason,
        /// Who took over (`headset`, `keyboard`, `expert`).
        by: String,
        detail: String,
    },
    /// A start recorded in words crease does not parse.
    Described(String),
}

/// How a takeover segment ended.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TakeoverEnd {
    /// The operator handed control back to the policy.
    HandedBack { by: String },
    /// The recording stopped while the operator was in control.
    RecordingStopped,
    /// The episode ended while the operator was in control.
    EpisodeEnded,
    /// An end recorded in words crease does not parse.
    Described(String),
}

impl TakeoverReason {
    pub const ALL: [TakeoverReason; 4] = [
        TakeoverReason::Grip,
        TakeoverReason::Key,
        TakeoverReason::Stalled,
        TakeoverReason::WentWrong,
    ];

    /// The reason as episodes and JSON write it.
    pub fn name(self) -> &'static str {
        match self {
            TakeoverReason::Grip => "grip",
            TakeoverReason::Key => "key",
            TakeoverReason::Stalled => "stalled",
            TakeoverReason::WentWrong => "went_wrong",
        }
    }

    fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|r| r.name() == name)
    }
}

impl fmt::Display for TakeoverReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl TakeoverStart {
    /// The start as an episode's text says it; never fails (see [`TakeoverStart::Described`]).
    pub fn parse(text: &str) -> Self {
        let (head, detail) = text.split_once(": ").unwrap_or((text, ""));
        let took = head.split_once(" by ").and_then(|(reason, by)| {
            Some(TakeoverStart::Took {
                reason: TakeoverReason::parse(reason)?,
                by: by.to_string(),
                detail: detail.to_string(),
            })
        });
        took.unwrap_or_else(|| TakeoverStart::Described(text.to_string()))
    }

    /// Why, where crease recorded it.
    pub fn reason(&self) -> Option<TakeoverReason> {
        match self {
            TakeoverStart::Took { reason, .. } => Some(*reason),
            TakeoverStart::Described(_) => None,
        }
    }
}

impl fmt::Display for TakeoverStart {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TakeoverStart::Took { reason, by, detail } if detail.is_empty() => {
                write!(f, "{reason} by {by}")
            }
            TakeoverStart::Took { reason, by, detail } => write!(f, "{reason} by {by}: {detail}"),
            TakeoverStart::Described(text) => f.write_str(text),
        }
    }
}

impl TakeoverEnd {
    /// The end as an episode's text says it; never fails (see [`TakeoverEnd::Described`]).
    pub fn parse(text: &str) -> Self {
        match text {
            "recording stopped" => TakeoverEnd::RecordingStopped,
            "episode ended" => TakeoverEnd::EpisodeEnded,
            _ => match text.strip_prefix("handed back by ") {
                Some(by) => TakeoverEnd::HandedBack { by: by.to_string() },
                None => TakeoverEnd::Described(text.to_string()),
            },
        }
    }
}

impl fmt::Display for TakeoverEnd {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TakeoverEnd::HandedBack { by } => write!(f, "handed back by {by}"),
            TakeoverEnd::RecordingStopped => f.write_str("recording stopped"),
            TakeoverEnd::EpisodeEnded => f.write_str("episode ended"),
            TakeoverEnd::Described(text) => f.write_str(text),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_and_ends_read_back_as_written_and_other_words_are_kept() {
        let starts = [
            TakeoverStart::Took {
                reason: TakeoverReason::WentWrong,
                by: "expert".into(),
                detail: "undid the fold: leg 2".into(),
            },
            TakeoverStart::Took {
                reason: TakeoverReason::Grip,
                by: "headset".into(),
                detail: String::new(),
            },
            TakeoverStart::Described("operator grabbed the cloth".into()),
        ];
        for start in starts {
            assert_eq!(TakeoverStart::parse(&start.to_string()), start);
        }
        assert_eq!(
            TakeoverStart::parse("nudged by hand"),
            TakeoverStart::Described("nudged by hand".into())
        );
        let ends = [
            TakeoverEnd::HandedBack {
                by: "keyboard".into(),
            },
            TakeoverEnd::RecordingStopped,
            TakeoverEnd::EpisodeEnded,
            TakeoverEnd::Described("power cut".into()),
        ];
        for end in ends {
            assert_eq!(TakeoverEnd::parse(&end.to_string()), end);
        }
    }
}
