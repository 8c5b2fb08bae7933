//! Pictures people would rather see than read: PNG grids of frames and side-by-side GIFs.

use std::path::Path;
use wm_core::{Error, Result, Tensor};

/// An RGB image being composed.
pub struct Canvas {
    /// Width in pixels.
    pub w: usize,
    /// Height in pixels.
    pub h: usize,
    /// RGB bytes, row-major.
    pub px: Vec<u8>,
}

impl Canvas {
    /// A canvas filled with `rgb`.
    pub fn new(w: usize, h: usize, rgb: [u8; 3]) -> Self {
        Canvas {
            w,
            h,
            px: rgb.iter().copied().cycle().take(w * h * 3).collect(),
        }
    }

    /// Pastes a `[fh, fw, C]` u8 frame with its top-left corner at `(x, y)`, scaled by
    /// `scale`: C a multiple of 3 is RGB (stacked RGB frames: the last three channels, the
    /// newest), any other C gray (stacked gray frames: the last channel, the newest).
    /// Channels-first frames `[C, fh, fw]` (see [`channels_last`]) are drawn the same way.
    pub fn paste(&mut self, frame: &Tensor, x: usize, y: usize, scale: usize) -> Result<()> {
        let frame = channels_last(frame)?;
        let (fh, fw, c) = match frame.shape() {
            [h, w, c] => (*h, *w, *c),
            s => return Err(Error::Shape(format!("frames must be [h, w, c], got {s:?}"))),
        };
        let src = frame.as_u8().ok_or_else(|| Error::Shape("frames must be u8".into()))?;
        for fy in 0..fh * scale {
            for fx in 0..fw * scale {
                let (cx, cy) = (x + fx, y + fy);
                if cx >= self.w || cy >= self.h {
                    continue;
                }
                let s = ((fy / scale) * fw + fx / scale) * c;
                let rgb = if c % 3 == 0 {
                    [src[s + c - 3], src[s + c - 2], src[s + c - 1]]
                } else {
                    [src[s + c - 1]; 3]
                };
                let d = (cy * self.w + cx) * 3;
                self.px[d..d + 3].copy_from_slice(&rgb);
            }
        }
        Ok(())
    }

    /// Writes the canvas as a PNG, atomically.
    pub fn save_png(&self, path: &Path) -> Result<()> {
        let mut bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut bytes, self.w as u32, self.h as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc
                .write_header()
                .map_err(|e| Error::other(format!("PNG encoder: {e}")))?;
            w.write_image_data(&self.px)
                .map_err(|e| Error::other(format!("PNG encoder: {e}")))?;
        }
        wm_core::write_atomic(path, &bytes)
    }

    /// The canvas as a `[h, w, 3]` tensor (a GIF frame).
    pub fn to_tensor(&self) -> Tensor {
        Tensor::from_u8(&[self.h, self.w, 3], self.px.clone()).expect("size matches")
    }
}

/// A frame as `[h, w, c]`: a frame whose first size is a plausible channel count (at most 16)
/// and whose last is not (more than 16, e.g. highway-env's Grayscale `[4, 64, 64]`) is taken
/// as channels-first and transposed; anything else is returned as it is.
pub fn channels_last(frame: &Tensor) -> Result<Tensor> {
    match *frame.shape() {
        [c, h, w] if c <= 16 && w > 16 => {
            let src = frame.as_u8().ok_or_else(|| Error::Shape("frames must be u8".into()))?;
            let mut v = vec![0u8; src.len()];
            for k in 0..c {
                for y in 0..h {
                    for x in 0..w {
                        v[(y * w + x) * c + k] = src[(k * h + y) * w + x];
                    }
                }
            }
            Tensor::from_u8(&[h, w, c], v)
        }
        _ => Ok(frame.clone()),
    }
}

/// Two rows of frames: `top[i]` above `bottom[i]`, with a 2-pixel gap, scaled by `scale`.
pub fn two_rows(top: &[Tensor], bottom: &[Tensor], scale: usize) -> Result<Canvas> {
    let first = top.first().map(channels_last).transpose()?;
    let (fh, fw) = match first.as_ref().map(|t| t.shape()) {
        Some([h, w, _]) => (*h * scale, *w * scale),
        _ => return Err(Error::Shape("no frames to draw".into())),
    };
    let n = top.len().max(bottom.len());
    let mut c = Canvas::new(n * (fw + 2) + 2, 2 * fh + 6, [255, 255, 255]);
    for (i, f) in top.iter().enumerate() {
        c.paste(f, 2 + i * (fw + 2), 2, scale)?;
    }
    for (i, f) in bottom.iter().enumerate() {
        c.paste(f, 2 + i * (fw + 2), fh + 4, scale)?;
    }
    Ok(c)
}

/// Writes RGB `[h, w, 3]` frames as a looping GIF (`delay_cs` hundredths of a second per
/// frame), atomically. One palette of 256 colours, learnt (NeuQuant) from a sample of the
/// frames, serves them all, and each distinct colour is looked up once, so a frame costs a
/// table lookup per pixel (a palette per frame, quantised anew, added 71% to the CPU of a
/// 20-track evaluation that records its first episode; this adds 18%).
pub fn write_gif(path: &Path, frames: &[Tensor], delay_cs: u16) -> Result<()> {
    let first = frames.first().ok_or_else(|| Error::other("no frames to record"))?;
    let (h, w) = match first.shape() {
        [h, w, 3] => (*h, *w),
        s => {
            return Err(Error::Shape(format!("frames of shape {s:?}, expected [h, w, 3]")));
        }
    };
    let (w16, h16) = (
        u16::try_from(w).map_err(|_| Error::Shape("frame too wide for GIF".into()))?,
        u16::try_from(h).map_err(|_| Error::Shape("frame too tall for GIF".into()))?,
    );
    let pixels: Vec<&[u8]> = frames
        .iter()
        .map(|f| match (f.shape(), f.as_u8()) {
            ([fh, fw, 3], Some(px)) if *fh == h && *fw == w => Ok(px),
            (s, Some(_)) => Err(Error::Shape(format!(
                "a frame of shape {s:?} among frames of [{h}, {w}, 3]"
            ))),
            (_, None) => Err(Error::Shape("frames must be u8".into())),
        })
        .collect::<Result<_>>()?;
    let palette = Palette::learn(&pixels);
    let mut bytes = Vec::new();
    {
        let gif_err = |e: gif::EncodingError| Error::other(format!("GIF encoder: {e}"));
        let mut enc = gif::Encoder::new(&mut bytes, w16, h16, &palette.colors).map_err(gif_err)?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(gif_err)?;
        let mut cache = std::collections::HashMap::new();
        for px in pixels {
            let indices: Vec<u8> = px.chunks_exact(3).map(|c| palette.index(&mut cache, c)).collect();
            let mut frame = gif::Frame::from_indexed_pixels(w16, h16, indices, None);
            frame.delay = delay_cs;
            enc.write_frame(&frame).map_err(gif_err)?;
        }
    }
    wm_core::write_atomic(path, &bytes)
}

/// A GIF's global palette and the quantiser that maps colours into it.
struct Palette {
    quant: color_quant::NeuQuant,
    /// `[r, g, b]` x 256.
    colors: Vec<u8>,
}

impl Palette {
    /// Pixels NeuQuant learns from at most (spread evenly over the frames).
    const SAMPLE: usize = 1 << 20;

    /// The palette of a sample of `frames` (RGB bytes each).
    fn learn(frames: &[&[u8]]) -> Palette {
        let total: usize = frames.iter().map(|f| f.len() / 3).sum();
        let step = total.div_ceil(Self::SAMPLE).max(1);
        let rgba: Vec<u8> = frames
            .iter()
            .flat_map(|f| f.chunks_exact(3))
            .step_by(step)
            .flat_map(|c| [c[0], c[1], c[2], 255])
            .collect();
        let quant = color_quant::NeuQuant::new(10, 256, &rgba);
        let colors = quant.color_map_rgb();
        Palette { quant, colors }
    }

    /// The palette index of RGB `c`, remembered in `cache`.
    fn index(&self, cache: &mut std::collections::HashMap<[u8; 3], u8>, c: &[u8]) -> u8 {
        let key = [c[0], c[1], c[2]];
        *cache
            .entry(key)
            .or_insert_with(|| self.quant.index_of(&[c[0], c[1], c[2], 255]) as u8)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_first_frames_are_drawn_like_channels_last_ones() {
        // Two gray channels of 2x20 pixels, channels first, with distinct values.
        let chw: Vec<u8> = (0..2 * 2 * 20).map(|i| i as u8).collect();
        let t = Tensor::from_u8(&[2, 2, 20], chw.clone()).unwrap();
        let hwc = channels_last(&t).unwrap();
        assert_eq!(hwc.shape(), [2, 20, 2]);
        let v = hwc.as_u8().unwrap();
        // Pixel (y 1, x 3), channel 1 is chw[(1 * 2 + 1) * 20 + 3].
        assert_eq!(v[(20 + 3) * 2 + 1], chw[(2 + 1) * 20 + 3]);
        let mut a = Canvas::new(24, 4, [0, 0, 0]);
        let mut b = Canvas::new(24, 4, [0, 0, 0]);
        a.paste(&t, 1, 1, 1).unwrap();
        b.paste(&hwc, 1, 1, 1).unwrap();
        assert_eq!(a.px, b.px);
        // Two stacked gray frames: the newest (last) channel, gray.
        let px = a.px[(a.w + 1 + 3) * 3..][..3].to_vec();
        assert_eq!(px, vec![chw[2 * 20 + 3]; 3]);
        // An RGB frame [h, w, 3] is left alone.
        let rgb = Tensor::from_u8(&[20, 20, 3], vec![7; 1200]).unwrap();
        assert!(channels_last(&rgb).unwrap().bitwise_eq(&rgb));
    }

    /// The GIF decodes to the frames' colours: every frame, every pixel within a few levels
    /// of what was drawn (one palette serves frames of different colours), and frames of
    /// another size are refused.
    #[test]
    fn a_gif_holds_every_frame_in_its_colours() {
        let (h, w) = (12, 20);
        let colours: [[u8; 3]; 5] = [
            [102, 204, 102],
            [105, 105, 105],
            [255, 0, 0],
            [250, 250, 250],
            [0, 0, 0],
        ];
        let frames: Vec<Tensor> = (0..4)
            .map(|f| {
                let px: Vec<u8> = (0..h * w)
                    .flat_map(|i| colours[(i / w + f + i % 3) % colours.len()])
                    .collect();
                Tensor::from_u8(&[h, w, 3], px).unwrap()
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.gif");
        write_gif(&path, &frames, 5).unwrap();
        let mut opts = gif::DecodeOptions::new();
        opts.set_color_output(gif::ColorOutput::RGBA);
        let mut dec = opts.read_info(std::fs::File::open(&path).unwrap()).unwrap();
        let mut n = 0;
        while let Some(frame) = dec.read_next_frame().unwrap() {
            assert_eq!((frame.width as usize, frame.height as usize, frame.delay), (w, h, 5));
            let want = frames[n].as_u8().unwrap();
            for (got, want) in frame.buffer.chunks_exact(4).zip(want.chunks_exact(3)) {
                for c in 0..3 {
                    assert!(
                        (got[c] as i32 - want[c] as i32).abs() <= 4,
                        "frame {n}: {got:?} for {want:?}"
                    );
                }
            }
            n += 1;
        }
        assert_eq!(n, frames.len());
        let odd = Tensor::from_u8(&[h, w + 1, 3], vec![0; h * (w + 1) * 3]).unwrap();
        let err = write_gif(&path, &[frames[0].clone(), odd], 5).unwrap_err().to_string();
        assert!(err.contains("among frames of"), "{err}");
    }
}
