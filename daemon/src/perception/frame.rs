//! Frames and the two resamplings the models need: the detector's letterbox and the embedder's
//! crops, each written straight into the model's planar (CHW) float tensor.
//!
//! Hand-written rather than an image-processing crate: both are one bilinear pass fused with
//! the normalisation and the HWC -> CHW transpose, which a general resize followed by a
//! conversion would do in three passes and two intermediate buffers.

use std::fmt;

/// An 8-bit RGB frame, rows top to bottom, pixels interleaved (`rgb8`).
#[derive(Clone, PartialEq, Eq)]
pub struct Rgb {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl fmt::Debug for Rgb {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Rgb({}x{})", self.width, self.height)
    }
}

/// A frame that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("cannot decode the image: {0}")]
    Decode(String),
    #[error("the image is {width}x{height}: too small or too large (1..=16384 a side)")]
    Size { width: usize, height: usize },
    #[error("{got} bytes of pixel data for {width}x{height} {encoding} (expected at least {want})")]
    Short { width: usize, height: usize, encoding: &'static str, got: usize, want: usize },
}

impl FrameError {
    /// The metrics label of this refusal.
    pub fn reason(&self) -> &'static str {
        match self {
            FrameError::Decode(_) => "decode_error",
            FrameError::Size { .. } => "bad_size",
            FrameError::Short { .. } => "short_data",
        }
    }
}

/// The largest side accepted: a 16k frame is 800 MB of RGB already.
pub const MAX_SIDE: usize = 16_384;

impl Rgb {
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Rgb, FrameError> {
        check_size(width, height)?;
        let want = width * height * 3;
        if data.len() != want {
            return Err(FrameError::Short { width, height, encoding: "rgb8", got: data.len(), want });
        }
        Ok(Rgb { width, height, data })
    }

    /// A JPEG or PNG file's bytes. The decoder is limited to [`MAX_SIDE`] a side and 512 MiB:
    /// a hostile file cannot make it allocate more.
    pub fn decode(bytes: &[u8]) -> Result<Rgb, FrameError> {
        let err = |e: &dyn std::fmt::Display| FrameError::Decode(e.to_string());
        let mut reader =
            image::ImageReader::new(std::io::Cursor::new(bytes)).with_guessed_format().map_err(|e| err(&e))?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(MAX_SIDE as u32);
        limits.max_image_height = Some(MAX_SIDE as u32);
        limits.max_alloc = Some(512 << 20);
        reader.limits(limits);
        let img = reader.decode().map_err(|e| err(&e))?;
        let rgb = img.into_rgb8();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        Rgb::new(w, h, rgb.into_raw())
    }

    #[cfg(test)]
    fn px(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

pub(crate) fn check_size(width: usize, height: usize) -> Result<(), FrameError> {
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(FrameError::Size { width, height });
    }
    Ok(())
}

/// An axis-aligned box in pixels, corners `(x1, y1)` top-left and `(x2, y2)` bottom-right.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct BoxXyxy {
    pub x1: f32,
    pub y1: f32,
    pub x2: f32,
    pub y2: f32,
}

impl BoxXyxy {
    pub fn from_center(cx: f32, cy: f32, w: f32, h: f32) -> BoxXyxy {
        BoxXyxy { x1: cx - w / 2.0, y1: cy - h / 2.0, x2: cx + w / 2.0, y2: cy + h / 2.0 }
    }
    pub fn width(&self) -> f32 {
        (self.x2 - self.x1).max(0.0)
    }
    pub fn height(&self) -> f32 {
        (self.y2 - self.y1).max(0.0)
    }
    pub fn area(&self) -> f32 {
        self.width() * self.height()
    }
    pub fn iou(&self, o: &BoxXyxy) -> f32 {
        let w = (self.x2.min(o.x2) - self.x1.max(o.x1)).max(0.0);
        let h = (self.y2.min(o.y2) - self.y1.max(o.y1)).max(0.0);
        let inter = w * h;
        let union = self.area() + o.area() - inter;
        if union > 0.0 { inter / union } else { 0.0 }
    }
    /// Clamped to a `width` x `height` image.
    pub fn clamp(&self, width: usize, height: usize) -> BoxXyxy {
        let (w, h) = (width as f32, height as f32);
        BoxXyxy {
            x1: self.x1.clamp(0.0, w),
            y1: self.y1.clamp(0.0, h),
            x2: self.x2.clamp(0.0, w),
            y2: self.y2.clamp(0.0, h),
        }
    }
}

/// The letterbox of an image into a model input: scaled to fit (aspect kept), centred, the
/// rest grey 114 (the YOLO convention, as Ultralytics' `LetterBox`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Letterbox {
    pub src_w: usize,
    pub src_h: usize,
    pub dst_w: usize,
    pub dst_h: usize,
    /// The image's size inside the input.
    pub new_w: usize,
    pub new_h: usize,
    pub left: usize,
    pub top: usize,
    /// Input pixels per image pixel, per axis (the rounding of `new_w`, `new_h` makes them
    /// differ by a hair from the common factor).
    pub sx: f32,
    pub sy: f32,
}

/// The grey of the padding, in 0-1.
pub const PAD_GREY: f32 = 114.0 / 255.0;

impl Letterbox {
    pub fn new(src_w: usize, src_h: usize, dst_w: usize, dst_h: usize) -> Letterbox {
        let r = (dst_w as f64 / src_w as f64).min(dst_h as f64 / src_h as f64);
        let new_w = ((src_w as f64 * r).round() as usize).clamp(1, dst_w);
        let new_h = ((src_h as f64 * r).round() as usize).clamp(1, dst_h);
        let left = (dst_w - new_w) / 2;
        let top = (dst_h - new_h) / 2;
        Letterbox {
            src_w,
            src_h,
            dst_w,
            dst_h,
            new_w,
            new_h,
            left,
            top,
            sx: new_w as f32 / src_w as f32,
            sy: new_h as f32 / src_h as f32,
        }
    }

    /// An image point in input coordinates.
    pub fn to_input(&self, x: f32, y: f32) -> (f32, f32) {
        (x * self.sx + self.left as f32, y * self.sy + self.top as f32)
    }

    /// An input point in image coordinates (the inverse of [`Letterbox::to_input`]).
    pub fn to_image(&self, x: f32, y: f32) -> (f32, f32) {
        ((x - self.left as f32) / self.sx, (y - self.top as f32) / self.sy)
    }

    pub fn box_to_image(&self, b: &BoxXyxy) -> BoxXyxy {
        let (x1, y1) = self.to_image(b.x1, b.y1);
        let (x2, y2) = self.to_image(b.x2, b.y2);
        BoxXyxy { x1, y1, x2, y2 }
    }

    /// Write the letterboxed image into `out`, a `3 x dst_h x dst_w` planar RGB tensor in 0-1.
    pub fn fill(&self, img: &Rgb, out: &mut [f32]) {
        assert_eq!(out.len(), 3 * self.dst_w * self.dst_h, "letterbox: tensor of the wrong size");
        assert_eq!((img.width, img.height), (self.src_w, self.src_h), "letterbox: image of another size");
        // Grey only where the image does not go: the bands above and below it, and left and
        // right of it on its rows (the resampling writes the rest).
        let (w, plane) = (self.dst_w, self.dst_w * self.dst_h);
        let (top, bottom) = (self.top * w, (self.top + self.new_h) * w);
        for p in out.chunks_exact_mut(plane) {
            p[..top].fill(PAD_GREY);
            p[bottom..].fill(PAD_GREY);
            for row in p[top..bottom].chunks_exact_mut(w) {
                row[..self.left].fill(PAD_GREY);
                row[self.left + self.new_w..].fill(PAD_GREY);
            }
        }
        let norm = Normalize { scale: [1.0 / 255.0; 3], bias: [0.0; 3] };
        let src = Rect { x: 0.0, y: 0.0, w: img.width as f32, h: img.height as f32 };
        let dst =
            Place { plane_w: self.dst_w, plane_h: self.dst_h, x: self.left, y: self.top, w: self.new_w, h: self.new_h };
        resample(img, src, dst, norm, out);
    }
}

/// Per channel: `value * scale + bias`, value in 0-255.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Normalize {
    pub scale: [f32; 3],
    pub bias: [f32; 3],
}

impl Normalize {
    /// ImageNet's mean and standard deviation on 0-1 values (OSNet, torchreid).
    pub fn imagenet() -> Normalize {
        let mean = [0.485f32, 0.456, 0.406];
        let std = [0.229f32, 0.224, 0.225];
        Normalize {
            scale: [1.0 / (255.0 * std[0]), 1.0 / (255.0 * std[1]), 1.0 / (255.0 * std[2])],
            bias: [-mean[0] / std[0], -mean[1] / std[1], -mean[2] / std[2]],
        }
    }
}

/// A source rectangle, in image pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rect {
    pub x: f32,
    pub y: f32,
    pub w: f32,
    pub h: f32,
}

/// Where a resampled rectangle goes in a planar tensor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Place {
    pub plane_w: usize,
    pub plane_h: usize,
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
}

/// One axis of a bilinear resampling: for each output index, the two source indices and the
/// weight of the second (pixel centres aligned, as OpenCV's `INTER_LINEAR`).
fn taps(src_start: f32, src_len: f32, src_max: usize, n: usize) -> Vec<(usize, usize, f32)> {
    let step = src_len / n as f32;
    let last = src_max.saturating_sub(1) as f32;
    (0..n)
        .map(|i| {
            let s = (src_start + (i as f32 + 0.5) * step - 0.5).clamp(0.0, last);
            let i0 = s.floor() as usize;
            let i1 = (i0 + 1).min(src_max - 1);
            (i0, i1, s - i0 as f32)
        })
        .collect()
}

/// Bilinear resampling of `src` (a rectangle of `img`) into `dst` of `out` (three planes of
/// `plane_w x plane_h`), normalised.
///
/// Separable: each source row that is needed is interpolated horizontally once into a float
/// row (the last two are kept: output rows walk down the source), then each output row is one
/// vertical blend of two of them. Bilinear in one pass would redo the horizontal blend for
/// every output row that reads the same source rows (all of them, when a crop is enlarged).
pub fn resample(img: &Rgb, src: Rect, dst: Place, norm: Normalize, out: &mut [f32]) {
    let plane = dst.plane_w * dst.plane_h;
    assert!(out.len() >= 3 * plane, "resample: tensor too small");
    assert!(dst.x + dst.w <= dst.plane_w && dst.y + dst.h <= dst.plane_h, "resample: outside the plane");
    let xs = taps(src.x, src.w, img.width, dst.w);
    let ys = taps(src.y, src.h, img.height, dst.h);
    let row_bytes = img.width * 3;
    // Horizontal pass of source row `y` into `row` (interleaved RGB floats, dst.w pixels).
    let horizontal = |y: usize, row: &mut [f32]| {
        let line = &img.data[y * row_bytes..(y + 1) * row_bytes];
        for (o, &(x0, x1, wx)) in row.chunks_exact_mut(3).zip(&xs) {
            let (a, b) = (&line[x0 * 3..x0 * 3 + 3], &line[x1 * 3..x1 * 3 + 3]);
            for c in 0..3 {
                o[c] = f32::from(a[c]) + (f32::from(b[c]) - f32::from(a[c])) * wx;
            }
        }
    };
    let mut rows = [vec![0f32; dst.w * 3], vec![0f32; dst.w * 3]];
    let mut have = [usize::MAX, usize::MAX];
    let (r_plane, rest) = out.split_at_mut(plane);
    let (g_plane, b_plane) = rest.split_at_mut(plane);
    for (j, &(y0, y1, wy)) in ys.iter().enumerate() {
        if have[0] != y0 {
            if have[1] == y0 {
                // The window moved down by one row: the lower row becomes the upper.
                rows.swap(0, 1);
                have.swap(0, 1);
            } else {
                horizontal(y0, &mut rows[0]);
                have[0] = y0;
            }
        }
        if have[1] != y1 {
            horizontal(y1, &mut rows[1]);
            have[1] = y1;
        }
        let base = (dst.y + j) * dst.plane_w + dst.x;
        let r_out = &mut r_plane[base..base + dst.w];
        let g_out = &mut g_plane[base..base + dst.w];
        let b_out = &mut b_plane[base..base + dst.w];
        let (top, bot) = (&rows[0], &rows[1]);
        for i in 0..dst.w {
            let k = i * 3;
            let v = |c: usize| (top[k + c] + (bot[k + c] - top[k + c]) * wy) * norm.scale[c] + norm.bias[c];
            r_out[i] = v(0);
            g_out[i] = v(1);
            b_out[i] = v(2);
        }
    }
}

/// A crop of `img` (the box, clamped) resized to `w x h` into one batch slot of `out`.
pub fn crop_into(img: &Rgb, b: &BoxXyxy, w: usize, h: usize, norm: Normalize, out: &mut [f32]) {
    let c = b.clamp(img.width, img.height);
    let src = Rect { x: c.x1, y: c.y1, w: c.width().max(1.0), h: c.height().max(1.0) };
    resample(img, src, Place { plane_w: w, plane_h: h, x: 0, y: 0, w, h }, norm, out);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient(w: usize, h: usize) -> Rgb {
        let mut data = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                data.extend([(x * 255 / w.max(2).saturating_sub(1).max(1)) as u8, (y * 255 / h.max(1)) as u8, 77]);
            }
        }
        Rgb::new(w, h, data).unwrap()
    }

    #[test]
    fn letterbox_of_a_wide_image_pads_top_and_bottom() {
        let lb = Letterbox::new(1280, 720, 640, 640);
        assert_eq!((lb.new_w, lb.new_h, lb.left, lb.top), (640, 360, 0, 140));
        let tall = Letterbox::new(300, 600, 640, 640);
        assert_eq!((tall.new_w, tall.new_h, tall.left, tall.top), (320, 640, 160, 0));
    }

    #[test]
    fn letterbox_inverse_returns_the_point() {
        for (w, h) in [(1280, 720), (300, 600), (640, 640), (1000, 999), (17, 3000)] {
            let lb = Letterbox::new(w, h, 640, 640);
            for (x, y) in [(0.0, 0.0), (w as f32, h as f32), (w as f32 / 3.0, h as f32 * 0.7)] {
                let (ix, iy) = lb.to_input(x, y);
                assert!((-1e-3..=640.001).contains(&ix) && (-1e-3..=640.001).contains(&iy), "{w}x{h}: {ix},{iy}");
                let (bx, by) = lb.to_image(ix, iy);
                assert!(
                    (bx - x).abs() < 1e-3 * w as f32 && (by - y).abs() < 1e-3 * h as f32,
                    "{w}x{h}: {x},{y} -> {bx},{by}"
                );
            }
        }
    }

    #[test]
    fn letterbox_fill_keeps_the_image_and_pads_grey() {
        let img = gradient(64, 32);
        let lb = Letterbox::new(64, 32, 32, 32);
        let mut t = vec![0f32; 3 * 32 * 32];
        lb.fill(&img, &mut t);
        assert_eq!((lb.top, lb.new_h), (8, 16));
        // Padding rows are grey in all three planes.
        for c in 0..3 {
            assert_eq!(t[c * 1024], PAD_GREY);
            assert_eq!(t[c * 1024 + 31 * 32 + 31], PAD_GREY);
        }
        // The blue channel is constant 77 inside the image.
        let inside = 2 * 1024 + (8 + 5) * 32 + 10;
        assert!((t[inside] - 77.0 / 255.0).abs() < 1e-6);
        // Red increases left to right along a row inside the image.
        let row = &t[(8 + 5) * 32..(8 + 6) * 32];
        assert!(row.windows(2).all(|p| p[1] >= p[0]), "{row:?}");
        // A tall image: grey left and right of it on every row, never inside.
        let tall = gradient(16, 64);
        let lb = Letterbox::new(16, 64, 32, 32);
        assert_eq!((lb.left, lb.new_w), (12, 8));
        let mut t = vec![0f32; 3 * 32 * 32];
        lb.fill(&tall, &mut t);
        for c in 0..3 {
            for y in [0, 17, 31] {
                assert_eq!(t[c * 1024 + y * 32 + 11], PAD_GREY);
                assert_eq!(t[c * 1024 + y * 32 + 20], PAD_GREY);
            }
        }
        assert!((t[2 * 1024 + 17 * 32 + 15] - 77.0 / 255.0).abs() < 1e-6, "inside the image");
    }

    #[test]
    fn an_identity_resample_copies_pixels() {
        let img = gradient(8, 4);
        let mut t = vec![0f32; 3 * 32];
        let norm = Normalize { scale: [1.0; 3], bias: [0.0; 3] };
        resample(
            &img,
            Rect { x: 0.0, y: 0.0, w: 8.0, h: 4.0 },
            Place { plane_w: 8, plane_h: 4, x: 0, y: 0, w: 8, h: 4 },
            norm,
            &mut t,
        );
        for y in 0..4 {
            for x in 0..8 {
                let p = img.px(x, y);
                for c in 0..3 {
                    assert_eq!(t[c * 32 + y * 8 + x], p[c] as f32);
                }
            }
        }
    }

    /// The one-pass bilinear formula, pixel by pixel: what the separable pass must equal.
    fn reference(img: &Rgb, src: Rect, w: usize, h: usize) -> Vec<f32> {
        let (xs, ys) = (taps(src.x, src.w, img.width, w), taps(src.y, src.h, img.height, h));
        let mut out = vec![0f32; 3 * w * h];
        for (j, &(y0, y1, wy)) in ys.iter().enumerate() {
            for (i, &(x0, x1, wx)) in xs.iter().enumerate() {
                for c in 0..3 {
                    let p = |x: usize, y: usize| f32::from(img.px(x, y)[c]);
                    let top = p(x0, y0) + (p(x1, y0) - p(x0, y0)) * wx;
                    let bot = p(x0, y1) + (p(x1, y1) - p(x0, y1)) * wx;
                    out[c * w * h + j * w + i] = top + (bot - top) * wy;
                }
            }
        }
        out
    }

    #[test]
    fn the_separable_resample_equals_one_pass_bilinear() {
        let mut data = Vec::new();
        for i in 0..(37 * 23 * 3) {
            data.push(((i * 7919) % 251) as u8);
        }
        let img = Rgb::new(37, 23, data).unwrap();
        let norm = Normalize { scale: [1.0; 3], bias: [0.0; 3] };
        for (src, w, h) in [
            (Rect { x: 0.0, y: 0.0, w: 37.0, h: 23.0 }, 11, 7), // down
            (Rect { x: 3.5, y: 2.0, w: 9.0, h: 15.0 }, 32, 64), // up (a crop)
            (Rect { x: 30.0, y: 20.0, w: 7.0, h: 3.0 }, 5, 9),  // at the far edges
        ] {
            let mut t = vec![0f32; 3 * w * h];
            resample(&img, src, Place { plane_w: w, plane_h: h, x: 0, y: 0, w, h }, norm, &mut t);
            let want = reference(&img, src, w, h);
            let diff = t.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(diff < 1e-3, "{src:?} -> {w}x{h}: differs by {diff}");
        }
    }

    #[test]
    fn a_crop_is_normalised_the_imagenet_way() {
        let img = Rgb::new(4, 4, vec![255; 48]).unwrap();
        let mut t = vec![0f32; 3 * 8 * 4];
        crop_into(&img, &BoxXyxy { x1: -5.0, y1: 1.0, x2: 3.0, y2: 9.0 }, 4, 8, Normalize::imagenet(), &mut t);
        assert!((t[0] - (1.0 - 0.485) / 0.229).abs() < 1e-5);
        assert!((t[3 * 8 * 4 - 1] - (1.0 - 0.406) / 0.225).abs() < 1e-5);
    }

    #[test]
    fn iou_and_clamp() {
        let a = BoxXyxy { x1: 0.0, y1: 0.0, x2: 10.0, y2: 10.0 };
        let b = BoxXyxy { x1: 5.0, y1: 0.0, x2: 15.0, y2: 10.0 };
        assert!((a.iou(&b) - 50.0 / 150.0).abs() < 1e-6);
        assert_eq!(a.iou(&BoxXyxy { x1: 20.0, y1: 20.0, x2: 30.0, y2: 30.0 }), 0.0);
        assert_eq!(
            BoxXyxy { x1: -3.0, y1: 2.0, x2: 99.0, y2: 5.0 }.clamp(10, 4),
            BoxXyxy { x1: 0.0, y1: 2.0, x2: 10.0, y2: 4.0 }
        );
    }

    #[test]
    fn bad_frames_are_refused() {
        assert_eq!(Rgb::new(0, 3, vec![]).unwrap_err().reason(), "bad_size");
        assert_eq!(Rgb::new(2, 2, vec![0; 11]).unwrap_err().reason(), "short_data");
        assert_eq!(Rgb::decode(b"not an image").unwrap_err().reason(), "decode_error");
        // A PNG header claiming 100000 x 100000 pixels: refused before any allocation.
        let mut png = b"\x89PNG\r\n\x1a\n\x00\x00\x00\x0dIHDR".to_vec();
        png.extend(100_000u32.to_be_bytes());
        png.extend(100_000u32.to_be_bytes());
        png.extend([8, 2, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(Rgb::decode(&png).unwrap_err().reason(), "decode_error");
    }
}
