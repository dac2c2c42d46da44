//! Frames to files: PNG (lossless), and GIF animations quantised to a fixed palette.

use super::palette::{gif_palette, quantise};
use super::Frame;
use std::io::Write;

/// Why a frame could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    /// The PNG encoder failed (its message).
    #[error("PNG: {0}")]
    Png(String),
    /// The GIF encoder or its writer failed.
    #[error("GIF: {0}")]
    Gif(#[from] gif::EncodingError),
    /// A frame too large for GIF, or of another size than the first.
    #[error("a GIF is at most 65535 pixels each way, and all its frames are one size")]
    GifSize,
}

/// The frame as a PNG file's bytes.
pub fn png(frame: &Frame) -> Result<Vec<u8>, EncodeError> {
    let mut pixmap = tiny_skia::Pixmap::new(frame.width, frame.height)
        .ok_or_else(|| EncodeError::Png("empty frame".into()))?;
    for (dst, src) in pixmap.data_mut().chunks_exact_mut(4).zip(frame.rgb.chunks_exact(3)) {
        dst.copy_from_slice(&[src[0], src[1], src[2], 255]);
    }
    pixmap.encode_png().map_err(|e| EncodeError::Png(e.to_string()))
}

/// Writes frames one by one into an endlessly looping GIF.
pub struct GifWriter<W: Write> {
    encoder: gif::Encoder<W>,
    width: u16,
    height: u16,
    /// Centiseconds each frame is shown.
    delay: u16,
    indices: Vec<u8>,
}

impl<W: Write> GifWriter<W> {
    /// `seconds_per_frame`: the simulation step for real-time playback (GIF delays are whole
    /// centiseconds; at least 2, which every viewer honours).
    pub fn new(out: W, width: u32, height: u32, seconds_per_frame: f64) -> Result<Self, EncodeError> {
        let (w, h) = (u16::try_from(width), u16::try_from(height));
        let (Ok(width), Ok(height)) = (w, h) else { return Err(EncodeError::GifSize) };
        let mut encoder = gif::Encoder::new(out, width, height, &gif_palette())?;
        encoder.set_repeat(gif::Repeat::Infinite)?;
        let delay = (seconds_per_frame * 100.0).round().clamp(2.0, u16::MAX as f64) as u16;
        Ok(Self { encoder, width, height, delay, indices: Vec::new() })
    }

    /// Appends one frame, quantised to the fixed palette; it must be the size the writer was made for.
    pub fn push(&mut self, frame: &Frame) -> Result<(), EncodeError> {
        if frame.width != self.width as u32 || frame.height != self.height as u32 {
            return Err(EncodeError::GifSize);
        }
        self.indices.clear();
        self.indices.extend(frame.rgb.chunks_exact(3).map(|p| quantise([p[0], p[1], p[2]])));
        let mut f = gif::Frame::from_indexed_pixels(self.width, self.height, self.indices.clone(), None);
        f.delay = self.delay;
        self.encoder.write_frame(&f)?;
        Ok(())
    }
}
