//! The raw V4L2 layer: the kernel's structs as `#[repr(C)]` copies of `linux/videodev2.h`, the
//! ioctl request numbers, and a safe [`Device`] that opens a capture node, lists its pixel
//! formats, and starts a memory-mapped [`Stream`] at a chosen size, format and frame rate.
//!
//! Only what crease needs is here: single-planar video capture with MMAP buffers. The layouts
//! are those of 64-bit Linux (x86_64, aarch64); the size assertions below refuse to compile
//! anywhere they would differ. This is the crate's only `unsafe` code.

use std::fmt;
use std::fs::OpenOptions;
use std::io;
use std::marker::PhantomData;
use std::mem::size_of;
use std::os::fd::{AsRawFd, OwnedFd};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::ptr::NonNull;
use std::time::Duration;

/// A V4L2 pixel format code: four ASCII characters packed little-endian (`YUYV`, `MJPG`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FourCc(pub u32);

impl FourCc {
    pub const YUYV: FourCc = FourCc::new(b"YUYV");
    pub const MJPEG: FourCc = FourCc::new(b"MJPG");

    /// The code of four characters, as `v4l2_fourcc` packs them.
    pub const fn new(code: &[u8; 4]) -> FourCc {
        FourCc(u32::from_le_bytes(*code))
    }
}

impl fmt::Display for FourCc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let bytes = self.0.to_le_bytes();
        let text: String = bytes
            .iter()
            .map(|&b| {
                if b.is_ascii_graphic() || b == b' ' {
                    b as char
                } else {
                    '?'
                }
            })
            .collect();
        write!(f, "{}", text.trim_end())
    }
}

/// The pixel formats crease converts to RGB.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// Packed 4:2:2 luma/chroma, 2 bytes a pixel: what a D435's colour node and most UVC cameras
    /// offer uncompressed.
    Yuyv,
    /// One JPEG image per frame, for sizes a USB 2 link cannot carry uncompressed.
    Mjpeg,
}

impl PixelFormat {
    /// The format's V4L2 code.
    pub fn fourcc(self) -> FourCc {
        match self {
            PixelFormat::Yuyv => FourCc::YUYV,
            PixelFormat::Mjpeg => FourCc::MJPEG,
        }
    }
}

/// What a capture stream is asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CaptureMode {
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    /// Frames per second.
    pub fps: u32,
}

/// What a node says it is (`VIDIOC_QUERYCAP`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Capability {
    /// The kernel driver (`uvcvideo`).
    pub driver: String,
    /// The device's name; the kernel truncates it to 31 bytes (a D435 reads
    /// `Intel(R) RealSense(TM) Depth Ca`).
    pub card: String,
    /// Where it is attached (`usb-0000:00:14.0-2`).
    pub bus_info: String,
    /// The capabilities of this node (not of the whole physical device).
    pub node_caps: u32,
}

/// One dequeued frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// The pixels: packed rows for YUYV (any row padding removed), the JPEG for MJPEG.
    pub data: Vec<u8>,
    /// When the driver captured it, nanoseconds on CLOCK_MONOTONIC; the dequeue time for a
    /// driver that does not stamp buffers with that clock.
    pub timestamp_ns: u64,
    /// The driver's frame counter: a gap means frames were lost.
    pub sequence: u32,
}

/// Why a V4L2 node could not be used; each names the node.
#[derive(Debug, thiserror::Error)]
pub enum V4l2Error {
    #[error("cannot open {}: {source}", path.display())]
    Open { path: PathBuf, source: io::Error },
    #[error("{}: {call} failed: {source}", path.display())]
    Call {
        path: PathBuf,
        call: &'static str,
        source: io::Error,
    },
    #[error("{} ({card}) is not a camera crease can stream from: {why}", path.display())]
    NotCapture {
        path: PathBuf,
        card: String,
        why: String,
    },
    #[error("{}: asked for {what} {requested}, the driver chose {got}", path.display())]
    Mismatch {
        path: PathBuf,
        what: &'static str,
        requested: String,
        got: String,
    },
    #[error("{}: the driver granted {granted} buffers, at least 2 are needed", path.display())]
    TooFewBuffers { path: PathBuf, granted: u32 },
    #[error("{}: no frame within {} ms", path.display(), timeout.as_millis())]
    Timeout { path: PathBuf, timeout: Duration },
    #[error("{}: frame {sequence} arrived damaged (V4L2_BUF_FLAG_ERROR)", path.display())]
    DamagedFrame { path: PathBuf, sequence: u32 },
    #[error("{}: the device is gone (poll reported 0x{revents:x})", path.display())]
    Gone { path: PathBuf, revents: i16 },
}

/// An open capture node, not yet streaming.
#[derive(Debug)]
pub struct Device {
    path: PathBuf,
    fd: OwnedFd,
    capability: Capability,
}

/// A streaming capture node with its memory-mapped buffers. Dropping it stops the stream
/// (`VIDIOC_STREAMOFF`), unmaps the buffers and closes the node, in that order.
#[derive(Debug)]
pub struct Stream {
    // Field order is drop order: the buffers are unmapped before the node is closed.
    buffers: Vec<MappedBuffer>,
    device: Device,
    mode: CaptureMode,
    bytes_per_line: usize,
}

/// The time now on CLOCK_MONOTONIC, the clock V4L2 stamps frames with.
pub fn monotonic_now() -> Duration {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `now` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut now) };
    assert_eq!(rc, 0, "CLOCK_MONOTONIC is always available");
    Duration::new(now.tv_sec as u64, now.tv_nsec as u32)
}

impl Device {
    /// Opens `path` non-blocking and checks that the node captures video and can stream; a
    /// D435's metadata node, for one, is refused with what it is instead.
    pub fn open(path: impl AsRef<Path>) -> Result<Device, V4l2Error> {
        let path = path.as_ref().to_path_buf();
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(&path)
            .map_err(|source| V4l2Error::Open {
                path: path.clone(),
                source,
            })?;
        let fd = OwnedFd::from(file);
        let mut raw: RawCapability = zeroed();
        if let Err(source) = ioctl(&fd, &QUERYCAP, &mut raw) {
            let call = QUERYCAP.name;
            return Err(V4l2Error::Call { path, call, source });
        }
        let device = Device {
            path,
            fd,
            capability: Capability::from_raw(&raw),
        };
        device.check_capture()?;
        Ok(device)
    }

    /// What the node says it is.
    pub fn capability(&self) -> &Capability {
        &self.capability
    }

    /// The pixel formats the node captures, in the driver's order.
    pub fn formats(&self) -> Result<Vec<FourCc>, V4l2Error> {
        let mut formats = Vec::new();
        loop {
            let mut desc: RawFmtDesc = zeroed();
            desc.index = formats.len() as u32;
            desc.type_ = BUF_TYPE_VIDEO_CAPTURE;
            match ioctl(&self.fd, &ENUM_FMT, &mut desc) {
                Ok(()) => formats.push(FourCc(desc.pixelformat)),
                // EINVAL past the last index is how the list ends.
                Err(e) if e.raw_os_error() == Some(libc::EINVAL) => return Ok(formats),
                Err(source) => return Err(self.call_error("VIDIOC_ENUM_FMT", source)),
            }
        }
    }

    /// Sets `mode` (size and format, then frame rate; either read back and refused if the
    /// driver chose otherwise), maps `buffers` buffers, queues them and starts streaming.
    pub fn start(self, mode: &CaptureMode, buffers: u32) -> Result<Stream, V4l2Error> {
        let bytes_per_line = self.set_format(mode)?;
        self.set_frame_rate(mode.fps)?;
        let buffers = self.map_buffers(buffers)?;
        let stream = Stream {
            buffers,
            device: self,
            mode: *mode,
            bytes_per_line,
        };
        for index in 0..stream.buffers.len() as u32 {
            stream.queue(index)?;
        }
        let mut kind = BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
        stream.device.ioctl(&STREAMON, &mut kind)?;
        Ok(stream)
    }

    fn check_capture(&self) -> Result<(), V4l2Error> {
        let caps = self.capability.node_caps;
        let why = if caps & CAP_VIDEO_CAPTURE == 0 {
            format!("it does not capture video ({})", describe_caps(caps))
        } else if caps & CAP_STREAMING == 0 {
            "it cannot stream (no V4L2_CAP_STREAMING)".to_string()
        } else {
            return Ok(());
        };
        Err(V4l2Error::NotCapture {
            path: self.path.clone(),
            card: self.capability.card.clone(),
            why,
        })
    }

    /// `VIDIOC_S_FMT`; returns the row stride the driver chose.
    fn set_format(&self, mode: &CaptureMode) -> Result<usize, V4l2Error> {
        let mut format: RawFormat = zeroed();
        format.type_ = BUF_TYPE_VIDEO_CAPTURE;
        format.pix.width = mode.width;
        format.pix.height = mode.height;
        format.pix.pixelformat = mode.format.fourcc().0;
        format.pix.field = FIELD_NONE;
        self.ioctl(&S_FMT, &mut format)?;
        let got = (format.pix.width, format.pix.height, format.pix.pixelformat);
        if got != (mode.width, mode.height, mode.format.fourcc().0) {
            return Err(self.mismatch(
                "format",
                format!("{}x{} {}", mode.width, mode.height, mode.format.fourcc()),
                format!("{}x{} {}", got.0, got.1, FourCc(got.2)),
            ));
        }
        Ok(format.pix.bytesperline as usize)
    }

    /// `VIDIOC_S_PARM`: the frame interval, read back. Within 1 %, since drivers round the
    /// interval to their own units (UVC: 100 ns).
    fn set_frame_rate(&self, fps: u32) -> Result<(), V4l2Error> {
        let mut parm: RawStreamParm = zeroed();
        parm.type_ = BUF_TYPE_VIDEO_CAPTURE;
        parm.capture.timeperframe = RawFract {
            numerator: 1,
            denominator: fps,
        };
        self.ioctl(&S_PARM, &mut parm)?;
        match frame_rate_mismatch(fps, &parm.capture) {
            Some(got) => Err(self.mismatch("frame rate", format!("{fps} fps"), got)),
            None => Ok(()),
        }
    }

    /// `VIDIOC_REQBUFS`, then `VIDIOC_QUERYBUF` and mmap for each buffer granted.
    fn map_buffers(&self, count: u32) -> Result<Vec<MappedBuffer>, V4l2Error> {
        let mut request: RawRequestBuffers = zeroed();
        request.count = count;
        request.type_ = BUF_TYPE_VIDEO_CAPTURE;
        request.memory = MEMORY_MMAP;
        self.ioctl(&REQBUFS, &mut request)?;
        if request.count < 2 {
            return Err(V4l2Error::TooFewBuffers {
                path: self.path.clone(),
                granted: request.count,
            });
        }
        (0..request.count)
            .map(|index| {
                let mut buffer = RawBuffer::mmap_capture(index);
                self.ioctl(&QUERYBUF, &mut buffer)?;
                MappedBuffer::map(&self.fd, buffer.m_offset, buffer.length)
                    .map_err(|source| self.call_error("mmap", source))
            })
            .collect()
    }

    fn ioctl<T: Plain>(&self, request: &Request<T>, arg: &mut T) -> Result<(), V4l2Error> {
        ioctl(&self.fd, request, arg).map_err(|source| self.call_error(request.name, source))
    }

    fn call_error(&self, call: &'static str, source: io::Error) -> V4l2Error {
        V4l2Error::Call {
            path: self.path.clone(),
            call,
            source,
        }
    }

    fn mismatch(&self, what: &'static str, requested: String, got: String) -> V4l2Error {
        V4l2Error::Mismatch {
            path: self.path.clone(),
            what,
            requested,
            got,
        }
    }
}

impl Stream {
    /// The mode the stream runs in, as the driver confirmed it.
    pub fn mode(&self) -> &CaptureMode {
        &self.mode
    }

    /// Waits up to `timeout` for a frame, copies it out and hands its buffer back to the driver.
    /// A frame the driver marked damaged is handed back too, and reported.
    pub fn next_frame(&mut self, timeout: Duration) -> Result<Frame, V4l2Error> {
        if !self.wait_readable(timeout)? {
            return Err(self.timeout(timeout));
        }
        let mut buffer = RawBuffer::mmap_capture(0);
        match ioctl(&self.device.fd, &DQBUF, &mut buffer) {
            Ok(()) => {}
            // Non-blocking: readable without a buffer ready (a spurious wake-up).
            Err(e) if e.raw_os_error() == Some(libc::EAGAIN) => return Err(self.timeout(timeout)),
            Err(source) => return Err(self.device.call_error("VIDIOC_DQBUF", source)),
        }
        let data = self.copy_out(&buffer);
        self.queue(buffer.index)?;
        if buffer.flags & BUF_FLAG_ERROR != 0 {
            return Err(V4l2Error::DamagedFrame {
                path: self.device.path.clone(),
                sequence: buffer.sequence,
            });
        }
        Ok(Frame {
            data,
            timestamp_ns: frame_time_ns(&buffer),
            sequence: buffer.sequence,
        })
    }

    /// poll(2) for a readable node; false on timeout (or a signal, which the caller's loop
    /// treats alike).
    fn wait_readable(&self, timeout: Duration) -> Result<bool, V4l2Error> {
        let mut pollfd = libc::pollfd {
            fd: self.device.fd.as_raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let millis = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
        // SAFETY: one valid, writable pollfd, and the count says one.
        let ready = unsafe { libc::poll(&mut pollfd, 1, millis) };
        if ready < 0 {
            let error = io::Error::last_os_error();
            if error.kind() == io::ErrorKind::Interrupted {
                return Ok(false);
            }
            return Err(self.device.call_error("poll", error));
        }
        // An error or hang-up without data persists (an unplugged camera): report it rather
        // than poll again at once forever.
        let broken = libc::POLLERR | libc::POLLHUP | libc::POLLNVAL;
        if pollfd.revents & libc::POLLIN == 0 && pollfd.revents & broken != 0 {
            return Err(V4l2Error::Gone {
                path: self.device.path.clone(),
                revents: pollfd.revents,
            });
        }
        Ok(ready > 0)
    }

    /// The frame's bytes; YUYV rows without the driver's padding, so they are packed.
    fn copy_out(&self, buffer: &RawBuffer) -> Vec<u8> {
        let mapped = self.buffers[buffer.index as usize].bytes();
        let used = &mapped[..(buffer.bytesused as usize).min(mapped.len())];
        match self.mode.format {
            PixelFormat::Mjpeg => used.to_vec(),
            PixelFormat::Yuyv => {
                packed_rows(used, self.bytes_per_line, self.mode.width as usize * 2)
            }
        }
    }

    fn queue(&self, index: u32) -> Result<(), V4l2Error> {
        self.device
            .ioctl(&QBUF, &mut RawBuffer::mmap_capture(index))
    }

    fn timeout(&self, timeout: Duration) -> V4l2Error {
        V4l2Error::Timeout {
            path: self.device.path.clone(),
            timeout,
        }
    }
}

impl Drop for Stream {
    fn drop(&mut self) {
        let mut kind = BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
        // Nothing to do about a failure here: closing the node stops the stream as well.
        let _ = self.device.ioctl(&STREAMOFF, &mut kind);
    }
}

/// What the driver chose instead of `fps`, if it chose otherwise or cannot set a rate at all.
fn frame_rate_mismatch(fps: u32, chosen: &RawCaptureParm) -> Option<String> {
    let RawFract {
        numerator,
        denominator,
    } = chosen.timeperframe;
    let got = if numerator == 0 {
        0.0
    } else {
        f64::from(denominator) / f64::from(numerator)
    };
    let settable = chosen.capability & CAP_TIMEPERFRAME != 0;
    let close = (got - f64::from(fps)).abs() <= 0.01 * f64::from(fps);
    (!settable || !close).then(|| format!("{got:.2} fps{}", if settable { "" } else { " (fixed)" }))
}

/// Rows of `row` bytes out of lines `stride` bytes apart (a driver may pad each line).
fn packed_rows(data: &[u8], stride: usize, row: usize) -> Vec<u8> {
    if stride <= row {
        return data.to_vec();
    }
    data.chunks(stride)
        .flat_map(|line| &line[..row.min(line.len())])
        .copied()
        .collect()
}

/// The driver's capture time when it is on CLOCK_MONOTONIC, else the dequeue time.
fn frame_time_ns(buffer: &RawBuffer) -> u64 {
    if buffer.flags & BUF_FLAG_TIMESTAMP_MASK == BUF_FLAG_TIMESTAMP_MONOTONIC {
        let time = buffer.timestamp;
        time.tv_sec as u64 * 1_000_000_000 + time.tv_usec as u64 * 1_000
    } else {
        monotonic_now().as_nanos() as u64
    }
}

impl Capability {
    fn from_raw(raw: &RawCapability) -> Capability {
        // Drivers that fill `device_caps` (all since Linux 3.3) describe the node there;
        // `capabilities` is the union over all of the device's nodes.
        let node_caps = if raw.capabilities & CAP_DEVICE_CAPS != 0 {
            raw.device_caps
        } else {
            raw.capabilities
        };
        Capability {
            driver: c_string(&raw.driver),
            card: c_string(&raw.card),
            bus_info: c_string(&raw.bus_info),
            node_caps,
        }
    }
}

/// A NUL-terminated byte array as text.
fn c_string(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

/// The kinds of node a capability word says it is, for the refusal message.
fn describe_caps(caps: u32) -> String {
    let known = [
        (CAP_VIDEO_CAPTURE, "video capture"),
        (CAP_VIDEO_CAPTURE_MPLANE, "multi-planar video capture"),
        (CAP_VIDEO_OUTPUT, "video output"),
        (CAP_META_CAPTURE, "metadata capture"),
    ];
    let names: Vec<&str> = known
        .iter()
        .filter(|(bit, _)| caps & bit != 0)
        .map(|&(_, name)| name)
        .collect();
    if names.is_empty() {
        format!("capabilities 0x{caps:08x}")
    } else {
        format!("it is a {} node", names.join(", "))
    }
}

/// One mmap'ed driver buffer, unmapped on drop.
#[derive(Debug)]
struct MappedBuffer {
    ptr: NonNull<libc::c_void>,
    len: usize,
}

// SAFETY: the mapping is owned by this value alone; the process shares it with no other value,
// so moving it to the capture thread is sound.
unsafe impl Send for MappedBuffer {}

impl MappedBuffer {
    fn map(fd: &OwnedFd, offset: u32, len: u32) -> io::Result<MappedBuffer> {
        let len = len as usize;
        // SAFETY: a fresh shared mapping of `len` bytes of the node at the offset the driver
        // gave for this buffer; nothing in the process aliases it yet.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd.as_raw_fd(),
                libc::off_t::from(offset),
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(io::Error::last_os_error());
        }
        let ptr = NonNull::new(ptr).ok_or_else(|| io::Error::other("mmap returned null"))?;
        Ok(MappedBuffer { ptr, len })
    }

    /// The buffer's bytes. Only read while the buffer is dequeued, when the driver leaves it be.
    fn bytes(&self) -> &[u8] {
        // SAFETY: `ptr` is a live mapping of `len` bytes (unmapped only in drop), and the
        // caller holds the buffer dequeued, so the driver does not write it meanwhile.
        unsafe { std::slice::from_raw_parts(self.ptr.as_ptr().cast::<u8>(), self.len) }
    }
}

impl Drop for MappedBuffer {
    fn drop(&mut self) {
        // SAFETY: exactly the mapping made in `map`, unmapped once, with no borrow of it alive.
        unsafe { libc::munmap(self.ptr.as_ptr(), self.len) };
    }
}

// ---- ioctl requests -------------------------------------------------------------------------

/// An ioctl request number tied to the type of its argument, so a call cannot pass a struct of
/// another size than the one encoded in the number.
struct Request<T> {
    code: u32,
    name: &'static str,
    arg: PhantomData<T>,
}

const IOC_WRITE: u32 = 1;
const IOC_READ: u32 = 2;

impl<T> Request<T> {
    /// `_IOC(dir, 'V', nr, sizeof(T))`: direction in bits 30-31, size in 16-29, type in 8-15.
    const fn new(dir: u32, nr: u8, name: &'static str) -> Request<T> {
        assert!(
            size_of::<T>() < 1 << 14,
            "ioctl argument too large to encode"
        );
        let code = (dir << 30) | ((size_of::<T>() as u32) << 16) | ((b'V' as u32) << 8) | nr as u32;
        Request {
            code,
            name,
            arg: PhantomData,
        }
    }

    /// `_IOR`: the kernel writes the argument.
    const fn read(nr: u8, name: &'static str) -> Request<T> {
        Request::new(IOC_READ, nr, name)
    }

    /// `_IOW`: the kernel reads the argument.
    const fn write(nr: u8, name: &'static str) -> Request<T> {
        Request::new(IOC_WRITE, nr, name)
    }

    /// `_IOWR`: both.
    const fn read_write(nr: u8, name: &'static str) -> Request<T> {
        Request::new(IOC_READ | IOC_WRITE, nr, name)
    }
}

const QUERYCAP: Request<RawCapability> = Request::read(0, "VIDIOC_QUERYCAP");
const ENUM_FMT: Request<RawFmtDesc> = Request::read_write(2, "VIDIOC_ENUM_FMT");
const S_FMT: Request<RawFormat> = Request::read_write(5, "VIDIOC_S_FMT");
const REQBUFS: Request<RawRequestBuffers> = Request::read_write(8, "VIDIOC_REQBUFS");
const QUERYBUF: Request<RawBuffer> = Request::read_write(9, "VIDIOC_QUERYBUF");
const QBUF: Request<RawBuffer> = Request::read_write(15, "VIDIOC_QBUF");
const DQBUF: Request<RawBuffer> = Request::read_write(17, "VIDIOC_DQBUF");
const STREAMON: Request<libc::c_int> = Request::write(18, "VIDIOC_STREAMON");
const STREAMOFF: Request<libc::c_int> = Request::write(19, "VIDIOC_STREAMOFF");
const S_PARM: Request<RawStreamParm> = Request::read_write(22, "VIDIOC_S_PARM");

/// ioctl(2), retried when a signal interrupts it.
fn ioctl<T: Plain>(fd: &OwnedFd, request: &Request<T>, arg: &mut T) -> io::Result<()> {
    loop {
        // SAFETY: `arg` is a live, exclusive `T`, the C layout the request number encodes (its
        // size is taken from `T` itself, and each `T` is asserted to match the kernel's size).
        let rc = unsafe {
            libc::ioctl(
                fd.as_raw_fd(),
                request.code as libc::Ioctl,
                std::ptr::from_mut(arg),
            )
        };
        if rc != -1 {
            return Ok(());
        }
        let error = io::Error::last_os_error();
        if error.kind() != io::ErrorKind::Interrupted {
            return Err(error);
        }
    }
}

// ---- kernel structs (linux/videodev2.h) ----------------------------------------------------

const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
const MEMORY_MMAP: u32 = 1;
const FIELD_NONE: u32 = 1;
const CAP_VIDEO_CAPTURE: u32 = 0x0000_0001;
const CAP_VIDEO_OUTPUT: u32 = 0x0000_0002;
const CAP_VIDEO_CAPTURE_MPLANE: u32 = 0x0000_1000;
const CAP_META_CAPTURE: u32 = 0x0080_0000;
const CAP_STREAMING: u32 = 0x0400_0000;
const CAP_DEVICE_CAPS: u32 = 0x8000_0000;
/// In `v4l2_captureparm.capability`: the frame interval can be set.
const CAP_TIMEPERFRAME: u32 = 0x1000;
const BUF_FLAG_ERROR: u32 = 0x0040;
const BUF_FLAG_TIMESTAMP_MASK: u32 = 0xe000;
const BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x2000;

/// Plain C data: all-zero bytes are a valid value of every implementor.
///
/// # Safety
/// Implement only for `#[repr(C)]` types made of integers, integer arrays and such types.
unsafe trait Plain: Sized {}

/// A zeroed kernel struct, as the API expects before the fields a call reads are filled in.
fn zeroed<T: Plain>() -> T {
    // SAFETY: `Plain` promises all-zero bytes are a valid `T`.
    unsafe { std::mem::zeroed() }
}

/// `struct v4l2_capability`.
#[repr(C)]
struct RawCapability {
    driver: [u8; 16],
    card: [u8; 32],
    bus_info: [u8; 32],
    _version: u32,
    capabilities: u32,
    device_caps: u32,
    _reserved: [u32; 3],
}

/// `struct v4l2_pix_format`.
#[repr(C)]
struct RawPixFormat {
    width: u32,
    height: u32,
    pixelformat: u32,
    field: u32,
    bytesperline: u32,
    _sizeimage: u32,
    _colorspace: u32,
    _priv: u32,
    _flags: u32,
    _ycbcr_enc: u32,
    _quantization: u32,
    _xfer_func: u32,
}

/// `struct v4l2_format` for single-planar capture. The kernel's `fmt` union is 200 bytes and
/// 8-aligned on 64-bit (it holds `v4l2_window`, which has pointers), hence the padding before
/// `pix` and the tail after it.
#[repr(C)]
struct RawFormat {
    type_: u32,
    _union_align: u32,
    pix: RawPixFormat,
    _union_rest: [u8; 200 - size_of::<RawPixFormat>()],
}

/// `struct v4l2_fract`.
#[repr(C)]
struct RawFract {
    numerator: u32,
    denominator: u32,
}

/// `struct v4l2_captureparm`.
#[repr(C)]
struct RawCaptureParm {
    capability: u32,
    _capturemode: u32,
    timeperframe: RawFract,
    _extendedmode: u32,
    _readbuffers: u32,
    _reserved: [u32; 4],
}

/// `struct v4l2_streamparm` for capture: `type` and the 200-byte `parm` union (4-aligned).
#[repr(C)]
struct RawStreamParm {
    type_: u32,
    capture: RawCaptureParm,
    _union_rest: [u8; 200 - size_of::<RawCaptureParm>()],
}

/// `struct v4l2_requestbuffers`.
#[repr(C)]
struct RawRequestBuffers {
    count: u32,
    type_: u32,
    memory: u32,
    _capabilities: u32,
    _flags: u8,
    _reserved: [u8; 3],
}

/// `struct v4l2_buffer`. The `m` union is read as its `offset` member (the MMAP case), which
/// sits at the union's start whatever the byte order; `timecode` is never used.
#[repr(C)]
struct RawBuffer {
    index: u32,
    type_: u32,
    bytesused: u32,
    flags: u32,
    _field: u32,
    timestamp: libc::timeval,
    _timecode: [u32; 4],
    sequence: u32,
    memory: u32,
    m_offset: u32,
    _m_rest: u32,
    length: u32,
    _reserved2: u32,
    _request_fd: i32,
}

impl RawBuffer {
    /// The fields every buffer call reads: which buffer, of which kind.
    fn mmap_capture(index: u32) -> RawBuffer {
        let mut buffer: RawBuffer = zeroed();
        buffer.index = index;
        buffer.type_ = BUF_TYPE_VIDEO_CAPTURE;
        buffer.memory = MEMORY_MMAP;
        buffer
    }
}

/// `struct v4l2_fmtdesc`.
#[repr(C)]
struct RawFmtDesc {
    index: u32,
    type_: u32,
    _flags: u32,
    _description: [u8; 32],
    pixelformat: u32,
    _mbus_code: u32,
    _reserved: [u32; 3],
}

// SAFETY (all six): `#[repr(C)]` structs of integers and integer arrays (and `timeval`, two
// integers), for which all-zero is valid.
unsafe impl Plain for RawCapability {}
unsafe impl Plain for RawFormat {}
unsafe impl Plain for RawStreamParm {}
unsafe impl Plain for RawRequestBuffers {}
unsafe impl Plain for RawBuffer {}
unsafe impl Plain for RawFmtDesc {}
// SAFETY: an integer.
unsafe impl Plain for libc::c_int {}

// The sizes `videodev2.h` has on 64-bit Linux; a mismatch would corrupt memory in the ioctls.
const _: () = assert!(size_of::<RawCapability>() == 104);
const _: () = assert!(size_of::<RawPixFormat>() == 48);
const _: () = assert!(size_of::<RawFormat>() == 208);
const _: () = assert!(size_of::<RawCaptureParm>() == 40);
const _: () = assert!(size_of::<RawStreamParm>() == 204);
const _: () = assert!(size_of::<RawRequestBuffers>() == 20);
const _: () = assert!(size_of::<RawBuffer>() == 88);
const _: () = assert!(std::mem::offset_of!(RawBuffer, timestamp) == 24);
const _: () = assert!(std::mem::offset_of!(RawBuffer, sequence) == 56);
const _: () = assert!(std::mem::offset_of!(RawBuffer, m_offset) == 64);
const _: () = assert!(std::mem::offset_of!(RawBuffer, length) == 72);
const _: () = assert!(size_of::<RawFmtDesc>() == 64);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_numbers_are_the_kernels() {
        // The values `videodev2.h` gives on x86_64 and aarch64 (e.g. from strace).
        assert_eq!(QUERYCAP.code, 0x8068_5600);
        assert_eq!(ENUM_FMT.code, 0xc040_5602);
        assert_eq!(S_FMT.code, 0xc0d0_5605);
        assert_eq!(REQBUFS.code, 0xc014_5608);
        assert_eq!(QUERYBUF.code, 0xc058_5609);
        assert_eq!(QBUF.code, 0xc058_560f);
        assert_eq!(DQBUF.code, 0xc058_5611);
        assert_eq!(STREAMON.code, 0x4004_5612);
        assert_eq!(STREAMOFF.code, 0x4004_5613);
        assert_eq!(S_PARM.code, 0xc0cc_5616);
    }

    #[test]
    fn fourcc_packs_and_prints_like_the_kernel() {
        assert_eq!(FourCc::YUYV.0, 0x5659_5559);
        assert_eq!(FourCc::MJPEG.0, 0x4750_4a4d);
        assert_eq!(FourCc::new(b"Z16 ").to_string(), "Z16");
        assert_eq!(FourCc(0x0102_0359).to_string(), "Y???");
    }

    #[test]
    fn the_node_capabilities_are_device_caps_when_the_driver_fills_them() {
        let mut raw: RawCapability = zeroed();
        raw.card[..4].copy_from_slice(b"D435");
        raw.capabilities = CAP_VIDEO_CAPTURE | CAP_META_CAPTURE | CAP_STREAMING | CAP_DEVICE_CAPS;
        raw.device_caps = CAP_META_CAPTURE | CAP_STREAMING;
        let capability = Capability::from_raw(&raw);
        assert_eq!(capability.card, "D435");
        assert_eq!(capability.node_caps, CAP_META_CAPTURE | CAP_STREAMING);
        assert_eq!(
            describe_caps(capability.node_caps),
            "it is a metadata capture node"
        );
        raw.capabilities &= !CAP_DEVICE_CAPS;
        assert_eq!(Capability::from_raw(&raw).node_caps, raw.capabilities);
    }

    #[test]
    fn the_frame_rate_is_checked_against_what_the_driver_chose() {
        let mut chosen: RawStreamParm = zeroed();
        chosen.capture.capability = CAP_TIMEPERFRAME;
        // UVC counts intervals in 100 ns: 30 fps reads back as 333333 / 10000000.
        chosen.capture.timeperframe = RawFract {
            numerator: 333_333,
            denominator: 10_000_000,
        };
        assert_eq!(frame_rate_mismatch(30, &chosen.capture), None);
        chosen.capture.timeperframe = RawFract {
            numerator: 1,
            denominator: 15,
        };
        let got = frame_rate_mismatch(30, &chosen.capture);
        assert_eq!(got.as_deref(), Some("15.00 fps"));
        chosen.capture.capability = 0;
        let got = frame_rate_mismatch(15, &chosen.capture);
        assert_eq!(got.as_deref(), Some("15.00 fps (fixed)"));
    }

    #[test]
    fn padded_yuyv_lines_are_packed() {
        // Two rows of 2 pixels (4 bytes) in lines of 6.
        let lines = [1, 2, 3, 4, 0, 0, 5, 6, 7, 8, 0, 0];
        assert_eq!(packed_rows(&lines, 6, 4), [1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(packed_rows(&lines[..8], 4, 4), lines[..8]);
    }

    #[test]
    fn frame_times_are_the_drivers_when_monotonic() {
        let mut buffer = RawBuffer::mmap_capture(0);
        buffer.timestamp = libc::timeval {
            tv_sec: 12,
            tv_usec: 345_678,
        };
        buffer.flags = BUF_FLAG_TIMESTAMP_MONOTONIC;
        assert_eq!(frame_time_ns(&buffer), 12_345_678_000);
        // Unknown clock: the dequeue time on CLOCK_MONOTONIC instead.
        buffer.flags = 0;
        let before = monotonic_now().as_nanos() as u64;
        let stamped = frame_time_ns(&buffer);
        assert!(stamped >= before && stamped <= monotonic_now().as_nanos() as u64);
    }

    #[test]
    fn opening_a_file_that_is_not_a_v4l2_node_names_it_and_the_ioctl() {
        let file = tempfile::NamedTempFile::new().unwrap();
        let error = Device::open(file.path()).unwrap_err();
        assert!(matches!(
            error,
            V4l2Error::Call {
                call: "VIDIOC_QUERYCAP",
                ..
            }
        ));
        let text = error.to_string();
        assert!(text.contains(&file.path().display().to_string()), "{text}");
        let missing = Device::open("/nonexistent/video9").unwrap_err();
        assert!(
            missing
                .to_string()
                .starts_with("cannot open /nonexistent/video9")
        );
    }
}
