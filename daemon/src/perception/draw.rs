//! The overlay of `swarm-reid-daemon detect --draw`: boxes, skeletons and keypoints drawn on
//! the frame. A few lines of rasterising rather than an image-processing crate for it.

use super::detect::{COCO_SKELETON, Detection};
use super::frame::Rgb;

const BOX: [u8; 3] = [255, 64, 32];
const BONE: [u8; 3] = [32, 220, 255];
const JOINT: [u8; 3] = [255, 255, 0];

fn put(img: &mut Rgb, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < img.width && (y as usize) < img.height {
        let i = (y as usize * img.width + x as usize) * 3;
        img.data[i..i + 3].copy_from_slice(&c);
    }
}

/// A line `thickness` pixels wide (Bresenham, stamped with a square).
fn line(img: &mut Rgb, (x0, y0): (f32, f32), (x1, y1): (f32, f32), thickness: i64, c: [u8; 3]) {
    let (mut x, mut y) = (x0.round() as i64, y0.round() as i64);
    let (xe, ye) = (x1.round() as i64, y1.round() as i64);
    let (dx, dy) = ((xe - x).abs(), -(ye - y).abs());
    let (sx, sy) = (if x < xe { 1 } else { -1 }, if y < ye { 1 } else { -1 });
    let mut err = dx + dy;
    let r = thickness / 2;
    // Bounded: at most dx + dy + 1 steps.
    for _ in 0..=(dx - dy) {
        for oy in -r..=r {
            for ox in -r..=r {
                put(img, x + ox, y + oy, c);
            }
        }
        if x == xe && y == ye {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x += sx;
        }
        if e2 <= dx {
            err += dx;
            y += sy;
        }
    }
}

fn dot(img: &mut Rgb, (x, y): (f32, f32), r: i64, c: [u8; 3]) {
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    for oy in -r..=r {
        for ox in -r..=r {
            if ox * ox + oy * oy <= r * r {
                put(img, cx + ox, cy + oy, c);
            }
        }
    }
}

/// Draw every detection; joints below `keypoint_threshold` are left out.
pub fn overlay(img: &mut Rgb, dets: &[Detection], keypoint_threshold: f32) {
    let t = ((img.width.max(img.height) / 400) as i64).max(1) + 1;
    for d in dets {
        let b = d.bbox;
        for (p, q) in [
            ((b.x1, b.y1), (b.x2, b.y1)),
            ((b.x2, b.y1), (b.x2, b.y2)),
            ((b.x2, b.y2), (b.x1, b.y2)),
            ((b.x1, b.y2), (b.x1, b.y1)),
        ] {
            line(img, p, q, t, BOX);
        }
        if d.keypoints.len() == 17 {
            for &(i, j) in &COCO_SKELETON {
                let (a, c) = (d.keypoints[i], d.keypoints[j]);
                if a.visibility >= keypoint_threshold && c.visibility >= keypoint_threshold {
                    line(img, (a.x, a.y), (c.x, c.y), t, BONE);
                }
            }
        }
        for k in d.keypoints.iter().filter(|k| k.visibility >= keypoint_threshold) {
            dot(img, (k.x, k.y), t + 1, JOINT);
        }
    }
}

/// Save as PNG.
pub fn save_png(img: &Rgb, path: &std::path::Path) -> Result<(), String> {
    let buf = image::RgbImage::from_raw(img.width as u32, img.height as u32, img.data.clone())
        .ok_or_else(|| "the frame's buffer does not match its size".to_string())?;
    buf.save_with_format(path, image::ImageFormat::Png).map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::detect::Keypoint;
    use crate::perception::frame::BoxXyxy;

    #[test]
    fn the_overlay_marks_box_edges_and_visible_joints_only() {
        let mut img = Rgb::new(100, 100, vec![0; 30_000]).unwrap();
        let mut kps = vec![Keypoint { x: 50.0, y: 50.0, visibility: 0.1 }; 17];
        kps[0] = Keypoint { x: 30.0, y: 40.0, visibility: 0.9 };
        let d = Detection {
            bbox: BoxXyxy { x1: 10.0, y1: 10.0, x2: 90.0, y2: 95.0 },
            score: 0.9,
            class: 0,
            keypoints: kps,
        };
        overlay(&mut img, &[d], 0.5);
        let at = |x: usize, y: usize| &img.data[(y * 100 + x) * 3..(y * 100 + x) * 3 + 3];
        assert_eq!(at(50, 10), BOX);
        assert_eq!(at(10, 60), BOX);
        assert_eq!(at(30, 40), JOINT);
        assert_eq!(at(50, 50), [0, 0, 0], "an invisible joint is not drawn");
        assert_eq!(at(5, 5), [0, 0, 0]);
    }
}
