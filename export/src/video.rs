//! One camera's MP4 files: H.264 from OpenH264, muxed at a 90 kHz timescale so that frame k of
//! a file is presented at exactly k / fps, which LeRobot's decoders require (within 1e-4 s).

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use muxide::api::{Muxer, MuxerBuilder, VideoCodec};
use openh264::OpenH264API;
use openh264::encoder::{
    Encoder, EncoderConfig, FrameRate, FrameType, IntraFramePeriod, QpRange, RateControlMode,
};
use openh264::formats::{RgbSliceU8, YUVBuffer};
use recorder::RgbImage;

use crate::tables::FileIndex;
use crate::{ExportError, Result, io_at};

/// A new video file is started past this size (LeRobot's `video_files_size_in_mb`).
pub const VIDEO_FILE_MB: u64 = 200;

/// A keyframe every this many frames, LeRobot's default GOP: any frame decodes after one more.
pub const KEYFRAME_EVERY: u32 = 2;

/// The MP4 files of one camera, written one episode after another.
pub struct CameraVideo {
    folder: PathBuf,
    fps: u32,
    file: FileIndex,
    open: Option<OpenFile>,
}

/// Where an episode's frames are in its camera's files.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VideoSpan {
    pub file: FileIndex,
    pub from_s: f64,
    pub to_s: f64,
}

struct OpenFile {
    path: PathBuf,
    encoder: Encoder,
    muxer: Muxer<BufWriter<File>>,
    frames: u64,
    bytes: u64,
}

impl CameraVideo {
    /// The videos of the feature whose folder is `folder` (`videos/<key>`).
    pub fn new(folder: PathBuf, fps: u32) -> CameraVideo {
        CameraVideo {
            folder,
            fps,
            file: FileIndex::default(),
            open: None,
        }
    }

    /// Appends an episode's images; its first frame is a keyframe, for seeking.
    pub fn append(&mut self, images: &[RgbImage]) -> Result<VideoSpan> {
        if self
            .open
            .as_ref()
            .is_some_and(|f| f.bytes > VIDEO_FILE_MB << 20)
        {
            self.close()?;
            self.file = self.file.next();
        }
        let open = match &mut self.open {
            Some(open) => open,
            None => self.open.insert(OpenFile::create(
                self.file.path_in(&self.folder, "mp4"),
                images.first(),
                self.fps,
            )?),
        };
        let from_s = open.frames as f64 / self.fps as f64;
        open.encoder.force_intra_frame();
        for image in images {
            open.write(image, self.fps)?;
        }
        Ok(VideoSpan {
            file: self.file,
            from_s,
            to_s: open.frames as f64 / self.fps as f64,
        })
    }

    /// Finishes the file being written.
    pub fn close(&mut self) -> Result<()> {
        match self.open.take() {
            Some(open) => open.finish(),
            None => Ok(()),
        }
    }
}

impl OpenFile {
    fn create(path: PathBuf, first: Option<&RgbImage>, fps: u32) -> Result<OpenFile> {
        let (width, height) = first.map_or((2, 2), |i| (i.width, i.height));
        let parent = path.parent().expect("a video path has a folder");
        std::fs::create_dir_all(parent).map_err(io_at(parent))?;
        let file = File::create(&path).map_err(io_at(&path))?;
        let muxer = MuxerBuilder::new(BufWriter::new(file))
            .video(VideoCodec::H264, width, height, fps as f64)
            .with_fast_start(true)
            .build()
            .map_err(|e| video_error(&path, e))?;
        // No rate control (it would skip frames to meet a bit rate, and every frame must be
        // there): quantisation from the QP range, fine enough that frames decode within a few
        // levels of the recording.
        let config = EncoderConfig::new()
            .max_frame_rate(FrameRate::from_hz(fps as f32))
            .rate_control_mode(RateControlMode::Off)
            .qp(QpRange::new(0, 12))
            .skip_frames(false)
            .intra_frame_period(IntraFramePeriod::from_num_frames(KEYFRAME_EVERY));
        let encoder = Encoder::with_api_config(OpenH264API::from_source(), config)
            .map_err(|e| video_error(&path, e))?;
        Ok(OpenFile {
            path,
            encoder,
            muxer,
            frames: 0,
            bytes: 0,
        })
    }

    fn write(&mut self, image: &RgbImage, fps: u32) -> Result<()> {
        let size = (image.width as usize, image.height as usize);
        let yuv = YUVBuffer::from_rgb8_source(RgbSliceU8::new(&image.data, size));
        let encoded = self
            .encoder
            .encode(&yuv)
            .map_err(|e| video_error(&self.path, e))?;
        let keyframe = match encoded.frame_type() {
            FrameType::IDR | FrameType::I => true,
            FrameType::P => false,
            other => {
                return Err(ExportError::Video {
                    path: self.path.clone(),
                    detail: format!("the encoder returned no picture ({other:?})"),
                });
            }
        };
        let data = encoded.to_vec();
        let pts = self.frames as f64 / fps as f64;
        (self.muxer.write_video(pts, &data, keyframe)).map_err(|e| video_error(&self.path, e))?;
        self.frames += 1;
        self.bytes += data.len() as u64;
        Ok(())
    }

    fn finish(mut self) -> Result<()> {
        let path = self.path;
        self.muxer
            .finish_in_place()
            .map_err(|e| video_error(&path, e))?;
        let writer = self.muxer.into_writer();
        let file = writer
            .into_inner()
            .map_err(|e| io_at(&path)(e.into_error()))?;
        file.sync_all().map_err(io_at(&path))
    }
}

fn video_error(path: &Path, error: impl std::fmt::Display) -> ExportError {
    ExportError::Video {
        path: path.to_path_buf(),
        detail: error.to_string(),
    }
}
