//! The camera videos: MP4 files demuxed with `re_mp4`, their H.264 samples decoded with
//! OpenH264 and their AV1 samples (LeRobot's default codec) with rav1d, an episode's frames at a
//! time (from the keyframe before its first frame), so memory holds one episode's images, not a
//! file's.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use openh264::decoder::{DecodeOptions, Decoder, Flush};
use openh264::formats::YUVSource;
use re_mp4::{Mp4, Sample, StsdBoxContent, TrackKind};
use recorder::RgbImage;

use crate::tables::{EpisodeEntry, FileIndex};
use crate::{ImportError, Result, io_at};

/// The video files of a dataset, each kept open while episodes come from it.
pub struct VideoFiles {
    root: PathBuf,
    fps: u32,
    open: HashMap<String, (FileIndex, VideoFile)>,
}

/// One demuxed MP4 file.
struct VideoFile {
    path: PathBuf,
    bytes: Vec<u8>,
    /// In decode order.
    samples: Vec<Sample>,
    /// Indices into `samples`, in presentation order.
    by_time: Vec<usize>,
    timescale: f64,
    codec: Codec,
}

/// How a file's samples decode.
enum Codec {
    H264 {
        /// SPS and PPS, from the avcC box.
        parameter_sets: Vec<Vec<u8>>,
        /// Bytes of each NAL unit's length prefix.
        length_size: usize,
    },
    Av1 {
        /// The av1C box's configuration OBUs (the sequence header), sent before the first
        /// sample in case the stream does not repeat it.
        config_obus: Vec<u8>,
    },
}

impl VideoFiles {
    pub fn new(root: &Path, fps: u32) -> VideoFiles {
        VideoFiles {
            root: root.to_path_buf(),
            fps,
            open: HashMap::new(),
        }
    }

    /// The episode's `count` frames of the video feature `key`: frame k at
    /// `from_timestamp + k / fps`.
    pub fn frames(
        &mut self,
        key: &str,
        entry: &EpisodeEntry,
        count: usize,
    ) -> Result<Vec<RgbImage>> {
        let span = *entry
            .videos
            .get(key)
            .expect("the layout's cameras were read per episode");
        let reopen = (self.open.get(key)).is_none_or(|(file, _)| *file != span.file);
        if reopen {
            let path = span
                .file
                .path_in(&self.root.join("videos").join(key), "mp4");
            self.open
                .insert(key.to_string(), (span.file, VideoFile::open(path)?));
        }
        let (_, video) = &self.open[key];
        let times: Vec<f64> = (0..count)
            .map(|k| span.from_s + k as f64 / self.fps as f64)
            .collect();
        video.frames_at(&times, 0.5 / self.fps as f64)
    }
}

impl VideoFile {
    fn open(path: PathBuf) -> Result<VideoFile> {
        let bytes = std::fs::read(&path).map_err(io_at(&path))?;
        let error = |detail: String| ImportError::Video {
            path: path.clone(),
            detail,
        };
        let mp4 = Mp4::read_bytes(&bytes).map_err(|e| error(format!("not a readable MP4: {e}")))?;
        let track = (mp4.tracks().values())
            .find(|t| t.kind == Some(TrackKind::Video))
            .ok_or_else(|| error("has no video track".into()))?;
        let codec = match &track.trak(&mp4).mdia.minf.stbl.stsd.contents {
            StsdBoxContent::Avc1(avc1) => {
                let avcc = &avc1.avcc.contents;
                Codec::H264 {
                    parameter_sets: (avcc.sequence_parameter_sets.iter())
                        .chain(&avcc.picture_parameter_sets)
                        .map(|nal| nal.bytes.clone())
                        .collect(),
                    length_size: avcc.length_size_minus_one as usize + 1,
                }
            }
            StsdBoxContent::Av01(av01) => Codec::Av1 {
                config_obus: av01.av1c.contents.config_obus.clone(),
            },
            _ => {
                let codec = track.codec_string(&mp4).unwrap_or_else(|| "unknown".into());
                return Err(error(format!(
                    "is {codec} video; crease decodes H.264 and AV1 (re-encode the videos to \
                     either)"
                )));
            }
        };
        let samples = track.samples.clone();
        let mut by_time: Vec<usize> = (0..samples.len()).collect();
        by_time.sort_by_key(|&i| samples[i].composition_timestamp);
        Ok(VideoFile {
            timescale: track.timescale as f64,
            path,
            bytes,
            samples,
            by_time,
            codec,
        })
    }

    /// The pictures shown at `times` (seconds), each the sample within `tolerance_s` of it.
    fn frames_at(&self, times: &[f64], tolerance_s: f64) -> Result<Vec<RgbImage>> {
        let wanted = (times.iter())
            .map(|&t| self.sample_at(t, tolerance_s))
            .collect::<Result<Vec<usize>>>()?;
        let (Some(&first), Some(&last)) = (wanted.iter().min(), wanted.iter().max()) else {
            return Ok(Vec::new());
        };
        // Decoding starts at the keyframe at or before the first wanted sample.
        let start = (0..=first)
            .rev()
            .find(|&i| self.samples[i].is_sync)
            .unwrap_or(0);
        let pictures = self.decode(start..=last)?;
        // The decoder returns pictures in presentation order.
        let mut decoded: Vec<usize> = (start..=last).collect();
        decoded.sort_by_key(|&i| self.samples[i].composition_timestamp);
        let picture_of: HashMap<usize, &RgbImage> = decoded.into_iter().zip(&pictures).collect();
        Ok(wanted.iter().map(|i| picture_of[i].clone()).collect())
    }

    /// The sample (decode-order index) shown nearest to `t`.
    fn sample_at(&self, t: f64, tolerance_s: f64) -> Result<usize> {
        let time_of = |i: usize| self.samples[i].composition_timestamp as f64 / self.timescale;
        let after = self.by_time.partition_point(|&i| time_of(i) < t);
        let nearest = [after.checked_sub(1), Some(after)]
            .into_iter()
            .flatten()
            .filter_map(|k| self.by_time.get(k).copied())
            .min_by(|&a, &b| (time_of(a) - t).abs().total_cmp(&(time_of(b) - t).abs()));
        match nearest {
            Some(i) if (time_of(i) - t).abs() <= tolerance_s => Ok(i),
            Some(i) => Err(self.error(format!(
                "has no frame at {t:.4} s (the nearest is at {:.4} s)",
                time_of(i)
            ))),
            None => Err(self.error("has no frames".into())),
        }
    }

    /// Decodes samples `range` (decode order) to RGB, in presentation order.
    fn decode(&self, range: std::ops::RangeInclusive<usize>) -> Result<Vec<RgbImage>> {
        let pictures = match &self.codec {
            Codec::H264 {
                parameter_sets,
                length_size,
            } => self.decode_h264(range.clone(), parameter_sets, *length_size)?,
            Codec::Av1 { config_obus } => self.decode_av1(range.clone(), config_obus)?,
        };
        if pictures.len() != range.clone().count() {
            return Err(self.error(format!(
                "decoded {} pictures from samples {} to {}; expected one each",
                pictures.len(),
                range.start(),
                range.end()
            )));
        }
        Ok(pictures)
    }

    fn decode_h264(
        &self,
        range: std::ops::RangeInclusive<usize>,
        parameter_sets: &[Vec<u8>],
        length_size: usize,
    ) -> Result<Vec<RgbImage>> {
        let decode_error = |e: openh264::Error| self.error(format!("H.264 decoding failed: {e}"));
        let mut decoder = Decoder::new().map_err(decode_error)?;
        let mut pictures = Vec::with_capacity(range.clone().count());
        let mut headers = Vec::new();
        for set in parameter_sets {
            headers.extend([0, 0, 0, 1]);
            headers.extend(set);
        }
        decoder.decode(&headers).map_err(decode_error)?;
        // No flush between samples: with B-frames the decoder holds pictures back to reorder
        // them, and a flush there breaks the stream. What it holds comes out at the end.
        let hold = DecodeOptions::new().flush_after_decode(Flush::NoFlush);
        for i in range {
            let packet = self.annex_b(&self.samples[i], length_size)?;
            let decoded = decoder.decode_with_options(&packet, hold.clone());
            if let Some(yuv) = decoded.map_err(decode_error)? {
                pictures.push(rgb(&yuv));
            }
        }
        for yuv in decoder.flush_remaining().map_err(decode_error)? {
            pictures.push(rgb(&yuv));
        }
        Ok(pictures)
    }

    /// AV1 samples are temporal units of OBUs, which rav1d reads as they are; it shows frames
    /// in presentation order, one per sample.
    fn decode_av1(
        &self,
        range: std::ops::RangeInclusive<usize>,
        config_obus: &[u8],
    ) -> Result<Vec<RgbImage>> {
        let decode_error = |e: dav1d::Error| self.error(format!("AV1 decoding failed: {e}"));
        let mut settings = dav1d::Settings::new();
        // One thread and no frame delay: pictures come out as their samples go in.
        settings.set_n_threads(1);
        settings.set_max_frame_delay(1);
        let mut decoder = dav1d::Decoder::with_settings(&settings).map_err(decode_error)?;
        let mut pictures = Vec::with_capacity(range.clone().count());
        for (k, i) in range.enumerate() {
            let mut packet = match k {
                0 => config_obus.to_vec(),
                _ => Vec::new(),
            };
            packet.extend(self.sample_bytes(&self.samples[i])?);
            let mut sent = decoder.send_data(packet, None, None, None);
            // Again: the decoder holds pictures that must come out before it takes the rest.
            while sent.is_err_and(|e| e.is_again()) {
                take_pictures(&mut decoder, &mut pictures).map_err(decode_error)?;
                sent = decoder.send_pending_data();
            }
            sent.map_err(decode_error)?;
            take_pictures(&mut decoder, &mut pictures).map_err(decode_error)?;
        }
        Ok(pictures)
    }

    fn sample_bytes(&self, sample: &Sample) -> Result<&[u8]> {
        (self.bytes.get(sample.byte_range()))
            .ok_or_else(|| self.error(format!("sample {} lies past the file's end", sample.id)))
    }

    /// A sample's length-prefixed NAL units with start codes instead, as OpenH264 reads them.
    fn annex_b(&self, sample: &Sample, length_size: usize) -> Result<Vec<u8>> {
        let data = self.sample_bytes(sample)?;
        let mut packet = Vec::with_capacity(data.len() + 16);
        let mut at = 0;
        while at + length_size <= data.len() {
            let prefix = &data[at..at + length_size];
            let length = prefix.iter().fold(0usize, |n, &b| n << 8 | b as usize);
            let nal = (data.get(at + length_size..at + length_size + length))
                .ok_or_else(|| self.error(format!("sample {} has a cut NAL unit", sample.id)))?;
            packet.extend([0, 0, 0, 1]);
            packet.extend(nal);
            at += length_size + length;
        }
        Ok(packet)
    }

    fn error(&self, detail: String) -> ImportError {
        ImportError::Video {
            path: self.path.clone(),
            detail,
        }
    }
}

/// Every picture the AV1 decoder has ready, as RGB.
fn take_pictures(
    decoder: &mut dav1d::Decoder,
    pictures: &mut Vec<RgbImage>,
) -> std::result::Result<(), dav1d::Error> {
    loop {
        match decoder.get_picture() {
            Ok(picture) => pictures.push(av1_rgb(&picture)),
            Err(e) if e.is_again() => return Ok(()),
            Err(e) => return Err(e),
        }
    }
}

/// An 8-bit AV1 picture as RGB: BT.601 limited range, as LeRobot's encoder writes (its
/// `yuv420p` without colour tags); 4:2:0 chroma shared by each 2x2 block, monochrome grey.
fn av1_rgb(picture: &dav1d::Picture) -> RgbImage {
    use dav1d::{PixelLayout, PlanarImageComponent as Plane};
    let (width, height) = (picture.width() as usize, picture.height() as usize);
    let y = picture.plane(Plane::Y);
    let y_stride = picture.stride(Plane::Y) as usize;
    let chroma = match picture.pixel_layout() {
        PixelLayout::I400 => None,
        layout => Some((
            picture.plane(Plane::U),
            picture.plane(Plane::V),
            picture.stride(Plane::U) as usize,
            match layout {
                PixelLayout::I420 => (1, 1),
                PixelLayout::I422 => (1, 0),
                _ => (0, 0),
            },
        )),
    };
    let mut data = Vec::with_capacity(width * height * 3);
    for row in 0..height {
        for column in 0..width {
            let luma = 1.164 * (y[row * y_stride + column] as f32 - 16.0);
            let (u, v) = match &chroma {
                Some((u, v, stride, (sx, sy))) => {
                    let at = (row >> sy) * stride + (column >> sx);
                    (u[at] as f32 - 128.0, v[at] as f32 - 128.0)
                }
                None => (0.0, 0.0),
            };
            let rgb = [
                luma + 1.596 * v,
                luma - 0.392 * u - 0.813 * v,
                luma + 2.017 * u,
            ];
            data.extend(rgb.map(|c| c.round().clamp(0.0, 255.0) as u8));
        }
    }
    RgbImage {
        width: width as u32,
        height: height as u32,
        data,
    }
}

fn rgb(yuv: &openh264::decoder::DecodedYUV<'_>) -> RgbImage {
    let (width, height) = yuv.dimensions();
    let mut data = vec![0; width * height * 3];
    yuv.write_rgb8(&mut data);
    RgbImage {
        width: width as u32,
        height: height as u32,
        data,
    }
}
