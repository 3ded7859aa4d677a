//! Salvaging episode files that a crash, a kill or a full disk left unfinished.
//!
//! Everything up to the last complete (CRC-checked) chunk is rewritten into a new, indexed MCAP
//! file beside the broken one, synced, and renamed over it, so at every moment the path holds
//! either the broken original or the complete salvage.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use enumset::enum_set;
use mcap::read::Options;
use mcap::records::Record;

use crate::error::{RecorderError, Result, io_at, mcap_at};
use crate::schema::metadata_name;

/// What recovery found in one episode file.
#[derive(Debug, Clone, PartialEq)]
pub enum FileCondition {
    /// A complete file with its summary: nothing to do.
    Intact,
    /// The file was unfinished; this much of it was salvaged and the file replaced.
    Recovered(Salvage),
    /// Not even the file's opening could be read; the file is left as it was.
    Unsalvageable { reason: String },
}

/// What a recovery kept.
#[derive(Debug, Clone, PartialEq)]
pub struct Salvage {
    pub messages: u64,
    /// Log times of the first and last salvaged message (0 when none).
    pub first_ns: u64,
    pub last_ns: u64,
    /// Size of the broken original and of the salvaged file.
    pub original_bytes: u64,
    pub salvaged_bytes: u64,
    /// Why reading the original stopped.
    pub stopped_at: String,
}

impl Salvage {
    /// Seconds between the first and last salvaged message.
    pub fn duration_s(&self) -> f64 {
        self.last_ns.saturating_sub(self.first_ns) as f64 * 1e-9
    }
}

/// Checks one episode file and salvages it if it is unfinished.
pub fn recover_file(path: &Path) -> Result<FileCondition> {
    if !path.exists() {
        return Err(RecorderError::MissingFile { path: path.into() });
    }
    let bytes = std::fs::read(path).map_err(io_at(path))?;
    if is_complete(&bytes) {
        return Ok(FileCondition::Intact);
    }
    let mut metadata = Vec::new();
    let stream = match mcap::read::LinearReader::new_with_options(
        &bytes,
        enum_set!(Options::IgnoreEndMagic),
    ) {
        Ok(stream) => stream,
        Err(e) => {
            return Ok(FileCondition::Unsalvageable {
                reason: e.to_string(),
            });
        }
    };
    let mut stopped_at = "the end of the data section".to_string();
    let mut saw_header = false;
    for record in stream {
        match record {
            Ok(Record::Header(_)) => saw_header = true,
            Ok(Record::Metadata(m)) => metadata.push(m),
            Ok(Record::DataEnd(_)) => break,
            Ok(_) => {}
            Err(e) => {
                stopped_at = e.to_string();
                break;
            }
        }
    }
    if !saw_header {
        return Ok(FileCondition::Unsalvageable {
            reason: format!("no MCAP header ({stopped_at})"),
        });
    }

    let salvage_path = sibling(path, "recovering");
    let file = File::create(&salvage_path).map_err(io_at(&salvage_path))?;
    let mut writer = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("")
        .library(format!("crease {} (recovered)", env!("CARGO_PKG_VERSION")))
        .create(std::io::BufWriter::new(file))
        .map_err(mcap_at(&salvage_path))?;
    let mut salvage = Salvage {
        messages: 0,
        first_ns: u64::MAX,
        last_ns: 0,
        original_bytes: bytes.len() as u64,
        salvaged_bytes: 0,
        stopped_at,
    };
    let messages = mcap::MessageStream::new_with_options(
        &bytes,
        enum_set!(Options::IgnoreEndMagic | Options::ValidateChunkCrcs),
    )
    .map_err(mcap_at(path))?;
    for message in messages {
        let message = match message {
            Ok(m) => m,
            Err(e) => {
                salvage.stopped_at = e.to_string();
                break;
            }
        };
        salvage.messages += 1;
        salvage.first_ns = salvage.first_ns.min(message.log_time);
        salvage.last_ns = salvage.last_ns.max(message.log_time);
        writer.write(&message).map_err(mcap_at(&salvage_path))?;
    }
    if salvage.messages == 0 {
        salvage.first_ns = 0;
    }
    for record in &metadata {
        writer
            .write_metadata(record)
            .map_err(mcap_at(&salvage_path))?;
    }
    let mut note = std::collections::BTreeMap::new();
    note.insert(
        "recovered_at".to_string(),
        humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string(),
    );
    note.insert("messages".to_string(), salvage.messages.to_string());
    note.insert("original_bytes".to_string(), bytes.len().to_string());
    note.insert("stopped_at".to_string(), salvage.stopped_at.clone());
    writer
        .write_metadata(&mcap::records::Metadata {
            name: metadata_name::RECOVERY.into(),
            metadata: note,
        })
        .map_err(mcap_at(&salvage_path))?;
    writer.finish().map_err(mcap_at(&salvage_path))?;
    let mut out = writer.into_inner();
    out.flush().map_err(io_at(&salvage_path))?;
    let file = out.into_inner().map_err(|e| RecorderError::Io {
        path: salvage_path.clone(),
        source: e.into_error(),
    })?;
    file.sync_all().map_err(io_at(&salvage_path))?;
    salvage.salvaged_bytes = file.metadata().map_err(io_at(&salvage_path))?.len();
    std::fs::rename(&salvage_path, path).map_err(io_at(path))?;
    sync_parent(path)?;
    Ok(FileCondition::Recovered(salvage))
}

/// Whether the file ends with a readable footer and summary.
pub(crate) fn is_complete(bytes: &[u8]) -> bool {
    mcap::read::footer(bytes).is_ok() && matches!(mcap::Summary::read(bytes), Ok(Some(_)))
}

/// `episodes/X.mcap` -> `episodes/X.mcap.<suffix>`.
fn sibling(path: &Path, suffix: &str) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{suffix}"));
    path.with_file_name(name)
}

/// Makes a rename durable.
fn sync_parent(path: &Path) -> Result<()> {
    let parent = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    File::open(parent)
        .and_then(|dir| dir.sync_all())
        .map_err(io_at(parent))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reader::EpisodeReader;
    use crate::testing::write_small_episode;

    #[test]
    fn a_truncated_file_is_salvaged_up_to_its_last_complete_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let whole = dir.path().join("whole.mcap");
        write_small_episode(&whole, 30);
        let bytes = std::fs::read(&whole).unwrap();
        let reference = EpisodeReader::open(&whole).unwrap();
        let mut salvaged_counts = Vec::new();
        for fraction in [0.3, 0.6, 0.9, 0.99] {
            let cut = dir.path().join(format!("cut{fraction}.mcap"));
            std::fs::write(&cut, &bytes[..(bytes.len() as f64 * fraction) as usize]).unwrap();
            let error = EpisodeReader::open(&cut)
                .err()
                .expect("an unfinished file is refused")
                .to_string();
            assert!(
                error.contains(&cut.display().to_string()) && error.contains("recover"),
                "{error}"
            );
            let FileCondition::Recovered(salvage) = recover_file(&cut).unwrap() else {
                panic!("unfinished")
            };
            let reader = EpisodeReader::open(&cut).unwrap();
            assert_eq!(reader.meta(), reference.meta(), "the metadata survives");
            assert!(reader.recovery().is_some());
            assert_eq!(
                salvage.messages,
                reader.message_counts().values().sum::<usize>() as u64
            );
            salvaged_counts.push(salvage.messages);
            assert_eq!(
                recover_file(&cut).unwrap(),
                FileCondition::Intact,
                "recovery is idempotent"
            );
        }
        assert!(
            salvaged_counts.windows(2).all(|w| w[0] <= w[1]),
            "{salvaged_counts:?}"
        );
        assert_eq!(recover_file(&whole).unwrap(), FileCondition::Intact);
    }

    #[test]
    fn garbage_is_reported_and_left_alone_and_a_missing_file_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let garbage = dir.path().join("garbage.mcap");
        std::fs::write(&garbage, b"this is not an mcap file at all").unwrap();
        assert!(matches!(
            recover_file(&garbage).unwrap(),
            FileCondition::Unsalvageable { .. }
        ));
        assert_eq!(
            std::fs::read(&garbage).unwrap(),
            b"this is not an mcap file at all"
        );
        let missing = dir.path().join("missing.mcap");
        let error = recover_file(&missing).unwrap_err().to_string();
        assert!(
            error.contains("missing.mcap") && error.contains("missing"),
            "{error}"
        );
    }
}
