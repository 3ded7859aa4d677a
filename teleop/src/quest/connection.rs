//! A framed connection over any async byte stream, used by the server and the stand-in headset.
//! Reading is cancel-safe (bytes accumulate in the buffer), so it can sit in a `select!`.

use bytes::BytesMut;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};

use super::frame::{Frame, FrameError, MAX_FRAME_LEN};

/// Why a connection stopped delivering frames.
#[derive(Debug, thiserror::Error)]
pub enum ConnectionError {
    #[error(transparent)]
    Frame(#[from] FrameError),
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
}

/// Frames in and out of one byte stream.
#[derive(Debug)]
pub struct Connection<S> {
    stream: S,
    buffer: BytesMut,
    out: Vec<u8>,
}

impl<S: AsyncRead + AsyncWrite + Unpin> Connection<S> {
    /// Wraps a connected stream.
    pub fn new(stream: S) -> Self {
        Connection {
            stream,
            buffer: BytesMut::with_capacity(4096),
            out: Vec::with_capacity(256),
        }
    }

    /// The next frame; `Ok(None)` when the peer closed cleanly between frames. The buffer never
    /// holds more than one capped frame plus one read's worth of bytes.
    pub async fn read_frame(&mut self) -> Result<Option<Frame>, ConnectionError> {
        loop {
            if let Some(frame) = Frame::parse(&mut self.buffer)? {
                return Ok(Some(frame));
            }
            if self.buffer.capacity() - self.buffer.len() < 1024 {
                // `reserve` reuses the space of consumed frames before growing.
                self.buffer.reserve(4096.min(MAX_FRAME_LEN));
            }
            if self.stream.read_buf(&mut self.buffer).await? == 0 {
                return if self.buffer.is_empty() {
                    Ok(None)
                } else {
                    Err(FrameError::Truncated {
                        buffered: self.buffer.len(),
                    }
                    .into())
                };
            }
        }
    }

    /// Sends one frame (one write, so TCP_NODELAY puts it on the wire at once).
    pub async fn write_frame(&mut self, frame: &Frame) -> Result<(), ConnectionError> {
        self.out.clear();
        frame.encode(&mut self.out);
        self.stream.write_all(&self.out).await?;
        Ok(())
    }

    /// Sends several frames in one write.
    pub async fn write_frames(&mut self, frames: &[Frame]) -> Result<(), ConnectionError> {
        self.out.clear();
        for frame in frames {
            frame.encode(&mut self.out);
        }
        self.stream.write_all(&self.out).await?;
        Ok(())
    }

    /// Whether a complete frame is already buffered, so reading it will not wait.
    pub fn has_buffered_frame(&self) -> bool {
        Frame::is_complete(&self.buffer)
    }

    /// The underlying stream.
    pub fn get_ref(&self) -> &S {
        &self.stream
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn frames_cross_a_stream_and_a_cut_frame_is_reported_as_truncated() {
        let (a, b) = tokio::io::duplex(64);
        let mut writer = Connection::new(a);
        let mut reader = Connection::new(b);
        let frames = vec![
            Frame::keepalive(),
            Frame::new("q2r_left_hand_pose", vec![7; 72]),
        ];
        let sent = frames.clone();
        let task = tokio::spawn(async move {
            writer.write_frames(&sent).await.unwrap();
            writer.stream.write_all(&[5, 0, 0, 0, b'a']).await.unwrap();
        });
        assert_eq!(reader.read_frame().await.unwrap(), Some(frames[0].clone()));
        assert_eq!(reader.read_frame().await.unwrap(), Some(frames[1].clone()));
        task.await.unwrap();
        assert!(matches!(
            reader.read_frame().await,
            Err(ConnectionError::Frame(FrameError::Truncated {
                buffered: 5
            }))
        ));
    }
}
