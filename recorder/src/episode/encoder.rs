//! The JPEG encoder pool: raw RGB frames are compressed here, off the control thread.
//!
//! `jpeg-encoder` is pure Rust (no system libjpeg to build or install) with AVX2 kernels picked
//! at run time, fast enough for three 640x480 cameras at 30 fps on two threads.

use std::thread::JoinHandle;

use crossbeam_channel::{Sender, TrySendError};

use super::compressed_image;
use super::sink::Job;

/// One raw frame to encode.
pub(crate) struct EncodeJob {
    pub channel: u16,
    pub camera: String,
    pub capture_ns: u64,
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

/// Threads that encode frames and pass them on to the writer thread.
pub(crate) struct EncoderPool {
    frames: Option<Sender<EncodeJob>>,
    workers: Vec<JoinHandle<()>>,
}

impl EncoderPool {
    /// `workers` threads, with room for `capacity` waiting frames.
    pub fn start(workers: usize, capacity: usize, quality: u8, output: Sender<Job>) -> Self {
        let workers = workers.max(1);
        let (frames, queue) = crossbeam_channel::bounded::<EncodeJob>(capacity.max(1));
        let workers = (0..workers)
            .map(|i| {
                let queue = queue.clone();
                let output = output.clone();
                std::thread::Builder::new()
                    .name(format!("jpeg-encoder-{i}"))
                    .spawn(move || {
                        for job in queue {
                            let data = compressed_image(
                                &job.camera,
                                job.capture_ns,
                                encode_jpeg(&job, quality),
                            );
                            // A gone writer means the recording stopped; it reports why.
                            if output
                                .send(Job::message(job.channel, job.capture_ns, data))
                                .is_err()
                            {
                                break;
                            }
                        }
                    })
                    .expect("the OS starts an encoder thread")
            })
            .collect();
        EncoderPool {
            frames: Some(frames),
            workers,
        }
    }

    /// Queues a frame, waiting for room; false only when the pool is gone.
    pub fn send(&self, job: EncodeJob) -> bool {
        self.frames
            .as_ref()
            .expect("open until drop")
            .send(job)
            .is_ok()
    }

    /// Queues a frame; false when the pool is saturated and the frame must be dropped.
    pub fn try_send(&self, job: EncodeJob) -> bool {
        match self.frames.as_ref().expect("open until drop").try_send(job) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => false,
        }
    }
}

impl Drop for EncoderPool {
    /// Encodes every queued frame, then stops the workers.
    fn drop(&mut self) {
        drop(self.frames.take());
        for worker in self.workers.drain(..) {
            let _ = worker.join();
        }
    }
}

/// JPEG bytes of a raw frame. Frames come from our own camera drivers with checked sizes, so an
/// encoder error is a bug, not bad input.
fn encode_jpeg(job: &EncodeJob, quality: u8) -> Vec<u8> {
    let mut jpeg = Vec::with_capacity(job.rgb.len() / 8);
    jpeg_encoder::Encoder::new(&mut jpeg, quality)
        .encode(
            &job.rgb,
            job.width as u16,
            job.height as u16,
            jpeg_encoder::ColorType::Rgb,
        )
        .expect("a checked RGB frame encodes");
    jpeg
}
