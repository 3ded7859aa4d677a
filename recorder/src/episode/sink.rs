//! The writer thread: owns the MCAP writer and the file, closes and syncs a chunk on schedule.

use std::collections::HashSet;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};

use super::{ChannelIds, EpisodeMeta, WriterOptions};
use crate::error::{RecorderError, Result};
use crate::schema::metadata_name;

/// Chunk compression of an episode file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    Zstd,
    Lz4,
}

/// Where the bytes of an episode go: a file, or in tests a disk that fills up. Its `flush` makes
/// everything written so far durable (it survives power loss), because the MCAP writer's `flush`
/// is the only hook it offers at the end of every chunk.
pub(crate) trait Sink: Write + Seek + Send + 'static {}

impl<T: Write + Seek + Send + 'static> Sink for T {}

/// A buffered file whose `flush` reaches the disk.
pub(crate) struct SyncedFile {
    inner: BufWriter<File>,
}

impl SyncedFile {
    pub fn new(file: File) -> Self {
        SyncedFile {
            inner: BufWriter::with_capacity(1 << 20, file),
        }
    }
}

impl Write for SyncedFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.inner.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()?;
        self.inner.get_ref().sync_data()
    }
}

impl Seek for SyncedFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

/// Work for the writer thread.
pub(crate) enum Job {
    Message {
        channel: u16,
        log_time: u64,
        data: Vec<u8>,
    },
    Metadata(mcap::records::Metadata),
}

impl Job {
    pub fn message(channel: u16, log_time: u64, data: Vec<u8>) -> Job {
        Job::Message {
            channel,
            log_time,
            data,
        }
    }
}

/// Counters shared between the control thread, the encoders and the writer thread.
#[derive(Default)]
pub(crate) struct SinkStats {
    pub frames_offered: AtomicU64,
    pub frames_written: AtomicU64,
    pub frames_dropped: AtomicU64,
    pub messages_written: AtomicU64,
    pub messages_dropped: AtomicU64,
    pub bytes_written: AtomicU64,
    pub max_flush_ns: AtomicU64,
    /// Log times of the first and last message written.
    pub bounds: Mutex<Option<(u64, u64)>>,
    /// Why the recording stopped, once it has.
    pub failure: Mutex<Option<String>>,
}

impl SinkStats {
    /// Records the first failure; later ones are consequences of it.
    pub fn fail(&self, reason: String) {
        let mut failure = self.failure.lock().expect("stats lock");
        if failure.is_none() {
            *failure = Some(reason);
        }
    }
}

/// The running writer thread and the queue that feeds it.
pub(crate) struct WriterThread {
    pub jobs: Sender<Job>,
    pub handle: JoinHandle<()>,
    pub stats: Arc<SinkStats>,
}

impl WriterThread {
    /// Writes the file's opening (header, schemas, channels, metadata), syncs it, and starts the
    /// thread that writes the rest.
    pub fn start<S: Sink>(
        path: &Path,
        sink: S,
        meta: &EpisodeMeta,
        cameras: &[String],
        options: &WriterOptions,
    ) -> Result<(WriterThread, ChannelIds)> {
        let fail = |e: &mcap::McapError| RecorderError::RecordingStopped {
            path: path.to_path_buf(),
            reason: with_causes(e),
        };
        let compression = match options.compression {
            Compression::Zstd => mcap::Compression::Zstd,
            Compression::Lz4 => mcap::Compression::Lz4,
        };
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(compression))
            .profile("")
            .library(format!("crease {}", env!("CARGO_PKG_VERSION")))
            // Compression on this thread only: the control loop's cores stay free.
            .compression_threads(0)
            .create(sink)
            .map_err(|e| fail(&e))?;
        let channels = ChannelIds::register(cameras, |topic, schema| {
            let schema_id = writer
                .add_schema(&schema.name, "protobuf", &schema.data)
                .map_err(|e| fail(&e))?;
            writer
                .add_channel(schema_id, topic, "protobuf", &Default::default())
                .map_err(|e| fail(&e))
        })?;
        writer
            .write_metadata(&mcap::records::Metadata {
                name: metadata_name::EPISODE.into(),
                metadata: meta.to_record(),
            })
            .map_err(|e| fail(&e))?;
        writer.flush().map_err(|e| fail(&e))?;

        let (jobs, queue) = crossbeam_channel::bounded(options.queue_capacity);
        let stats = Arc::new(SinkStats::default());
        let images: HashSet<u16> = channels.cameras.values().copied().collect();
        let run = Run {
            path: path.to_path_buf(),
            writer,
            queue,
            stats: stats.clone(),
            images,
            sequences: Default::default(),
            flush_interval: options.flush_interval,
        };
        let handle = std::thread::Builder::new()
            .name("episode-writer".into())
            .spawn(move || run.run())
            .map_err(crate::error::io_at(path))?;
        Ok((
            WriterThread {
                jobs,
                handle,
                stats,
            },
            channels,
        ))
    }
}

struct Run<S: Sink> {
    path: PathBuf,
    writer: mcap::Writer<S>,
    queue: Receiver<Job>,
    stats: Arc<SinkStats>,
    images: HashSet<u16>,
    sequences: std::collections::HashMap<u16, u32>,
    flush_interval: Duration,
}

impl<S: Sink> Run<S> {
    fn run(mut self) {
        match self.write_all() {
            Ok(()) => {
                let Run {
                    path,
                    mut writer,
                    stats,
                    ..
                } = self;
                // `finish` writes the summary; flushing the sink then makes it durable.
                let finished = writer
                    .finish()
                    .map_err(|e| with_causes(&e))
                    .and_then(|_| writer.into_inner().flush().map_err(|e| with_causes(&e)));
                if let Err(e) = finished {
                    stats.fail(format!("writing {} failed: {e}", path.display()));
                }
            }
            Err(reason) => {
                self.stats.fail(reason);
                // Keep draining so senders never block on a dead writer; what was synced stays.
                while self.queue.recv().is_ok() {}
            }
        }
    }

    fn write_all(&mut self) -> Result<(), String> {
        let mut next_flush = Instant::now() + self.flush_interval;
        loop {
            let wait = next_flush.saturating_duration_since(Instant::now());
            match self.queue.recv_timeout(wait) {
                Ok(job) => self.write(job)?,
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            if Instant::now() >= next_flush {
                self.flush()?;
                next_flush = Instant::now() + self.flush_interval;
            }
        }
        Ok(())
    }

    fn write(&mut self, job: Job) -> Result<(), String> {
        match job {
            Job::Message {
                channel,
                log_time,
                data,
            } => {
                let sequence = self.sequences.entry(channel).or_default();
                *sequence += 1;
                let header = mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: *sequence,
                    log_time,
                    publish_time: log_time,
                };
                self.writer
                    .write_to_known_channel(&header, &data)
                    .map_err(|e| self.describe(&e))?;
                let stats = &self.stats;
                stats.messages_written.fetch_add(1, Ordering::Relaxed);
                stats
                    .bytes_written
                    .fetch_add(data.len() as u64, Ordering::Relaxed);
                if self.images.contains(&channel) {
                    stats.frames_written.fetch_add(1, Ordering::Relaxed);
                }
                let mut bounds = stats.bounds.lock().expect("stats lock");
                *bounds = Some(match *bounds {
                    None => (log_time, log_time),
                    Some((first, last)) => (first.min(log_time), last.max(log_time)),
                });
            }
            Job::Metadata(record) => self
                .writer
                .write_metadata(&record)
                .map_err(|e| self.describe(&e))?,
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<(), String> {
        let started = Instant::now();
        self.writer.flush().map_err(|e| self.describe(&e))?;
        let ns = started.elapsed().as_nanos() as u64;
        self.stats.max_flush_ns.fetch_max(ns, Ordering::Relaxed);
        Ok(())
    }

    fn describe(&self, error: &mcap::McapError) -> String {
        format!(
            "writing {} failed: {}",
            self.path.display(),
            with_causes(error)
        )
    }
}

/// An error and its chain of causes, e.g. "I/O error ...: No space left on device (os error 28)".
pub(crate) fn with_causes(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(cause) = source {
        let cause_text = cause.to_string();
        if !text.contains(&cause_text) {
            text = format!("{text}: {cause_text}");
        }
        source = cause.source();
    }
    text
}
