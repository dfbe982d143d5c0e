//! A V4L2 camera (cargo feature `v4l2`, the `v4l` crate): memory-mapped capture on a thread
//! of its own. MJPEG is asked for (decoded on the perception thread, like a file); a camera that
//! only gives YUYV is converted here. Frames go into the drop-oldest queue.

use super::{FrameQueue, Pixels, RawFrame, SourceConfig, offer, yuyv_to_rgb};
use crate::metrics::Metrics;
use tokio_util::sync::CancellationToken;
use v4l::FourCC;
use v4l::buffer::Type;
use v4l::io::traits::CaptureStream;
use v4l::prelude::*;
use v4l::video::Capture;

/// Capture until `stop`; a camera error is logged and counted, then the thread retries the
/// device every two seconds (a USB camera unplugged and plugged back).
pub fn run(cfg: &SourceConfig, queue: &FrameQueue, metrics: &Metrics, stop: &CancellationToken) {
    let mut seq = 0u64;
    while !stop.is_cancelled() {
        if let Err(e) = capture(cfg, queue, metrics, stop, &mut seq) {
            metrics.frame_dropped("camera_error");
            tracing::error!(device = %cfg.device.display(), error = %e, "camera error; retrying in 2 s");
            std::thread::sleep(std::time::Duration::from_secs(2));
        }
    }
}

fn capture(
    cfg: &SourceConfig,
    queue: &FrameQueue,
    metrics: &Metrics,
    stop: &CancellationToken,
    seq: &mut u64,
) -> std::io::Result<()> {
    let dev = Device::with_path(&cfg.device)?;
    let mut fmt = dev.format()?;
    fmt.width = cfg.width;
    fmt.height = cfg.height;
    fmt.fourcc = FourCC::new(b"MJPG");
    let mut fmt = dev.set_format(&fmt)?;
    if fmt.fourcc != FourCC::new(b"MJPG") {
        let mut yuyv = fmt;
        yuyv.fourcc = FourCC::new(b"YUYV");
        fmt = dev.set_format(&yuyv)?;
    }
    let mjpeg = fmt.fourcc == FourCC::new(b"MJPG");
    if !mjpeg && fmt.fourcc != FourCC::new(b"YUYV") {
        return Err(std::io::Error::other(format!("the camera offers {}, neither MJPG nor YUYV", fmt.fourcc)));
    }
    tracing::info!(device = %cfg.device.display(), width = fmt.width, height = fmt.height, fourcc = %fmt.fourcc, "camera source");
    let mut stream = MmapStream::with_buffers(&dev, Type::VideoCapture, 4)?;
    while !stop.is_cancelled() {
        let (buf, meta) = stream.next()?;
        let used = (meta.bytesused as usize).min(buf.len());
        let pixels = if mjpeg {
            Pixels::Encoded(buf[..used].to_vec())
        } else {
            match yuyv_to_rgb(&buf[..used], fmt.width as usize, fmt.height as usize) {
                Ok(img) => Pixels::Rgb(img),
                Err(reason) => {
                    metrics.frame_dropped(reason);
                    continue;
                }
            }
        };
        offer(queue, metrics, RawFrame { seq: *seq, origin: cfg.device.display().to_string(), pixels, stamp: None });
        *seq += 1;
    }
    Ok(())
}
