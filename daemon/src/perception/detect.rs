//! YOLOv8 / YOLO11 output decoding: the layout recognised from the model, boxes above the score
//! threshold, non-maximum suppression, keypoints.
//!
//! Ultralytics exports have no NMS inside: one output `[1, C, A]`, A anchors (8400 at 640 px),
//! each a column `cx, cy, w, h` (input pixels), then either one score per class (`detect`,
//! `C = 4 + classes`) or one person score and `K x (x, y, visibility)` (`pose`,
//! `C = 5 + 3K`, 56 for the 17 COCO keypoints).

use super::frame::{BoxXyxy, Letterbox};

/// COCO's 17 keypoints, in the order of YOLO pose models.
pub const COCO_KEYPOINTS: [&str; 17] = [
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
];

/// COCO's skeleton, as pairs of keypoint indices (for drawing).
pub const COCO_SKELETON: [(usize, usize); 16] = [
    (15, 13),
    (13, 11),
    (16, 14),
    (14, 12),
    (11, 12),
    (5, 11),
    (6, 12),
    (5, 6),
    (5, 7),
    (6, 8),
    (7, 9),
    (8, 10),
    (0, 1),
    (0, 2),
    (1, 3),
    (2, 4),
];

/// What a detector's output holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// Boxes and one score per class.
    Detect { classes: usize },
    /// Boxes, one person score, keypoints.
    Pose { keypoints: usize },
}

/// How the layout is chosen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LayoutChoice {
    /// From the model's metadata (`task`, `kpt_shape`: Ultralytics writes them), else from the
    /// shape: 56 channels is pose with 17 keypoints, anything else detect.
    #[default]
    Auto,
    Detect,
    Pose,
}

/// The decoded output geometry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct OutputShape {
    pub layout: Layout,
    pub channels: usize,
    pub anchors: usize,
    /// `[1, A, C]` instead of `[1, C, A]` (some exporters transpose).
    pub anchors_first: bool,
}

/// Recognise the layout of a `[1, C, A]` (or `[1, A, C]`) output. `task` and `kpt_shape` are
/// the model's metadata, when it has them.
pub fn parse_layout(
    shape: &[i64],
    choice: LayoutChoice,
    task: Option<&str>,
    kpt_shape: Option<&str>,
) -> Result<OutputShape, String> {
    let dims: Vec<usize> = match shape {
        [b, c, a] if *b == 1 || *b == -1 => {
            if *c <= 0 || *a <= 0 {
                return Err(format!("output {shape:?}: the channel and anchor dimensions must be fixed"));
            }
            vec![*c as usize, *a as usize]
        }
        _ => return Err(format!("output {shape:?}: expected [1, channels, anchors] (a YOLOv8/YOLO11 export)")),
    };
    // Ultralytics' layout is [1, C, A]; channels are far fewer than anchors (56 vs 8400), so
    // a first dimension larger than a usable second one is a transposed export, [1, A, C].
    let (channels, anchors, anchors_first) =
        if dims[0] > dims[1] && dims[1] >= 5 { (dims[1], dims[0], true) } else { (dims[0], dims[1], false) };
    if channels < 5 {
        return Err(format!("output {shape:?}: {channels} channels, a detector needs at least 5 (4 box + 1 score)"));
    }
    let meta_keypoints = kpt_shape.and_then(|s| {
        let nums: Vec<usize> =
            s.trim_matches(|c| c == '[' || c == ']').split(',').filter_map(|p| p.trim().parse().ok()).collect();
        (nums.len() == 2 && nums[1] == 3).then_some(nums[0])
    });
    let pose = match choice {
        LayoutChoice::Pose => true,
        LayoutChoice::Detect => false,
        LayoutChoice::Auto => match task {
            Some("pose") => true,
            Some(_) => false,
            None => meta_keypoints.is_some() || channels == 56,
        },
    };
    let layout = if pose {
        let k = meta_keypoints.unwrap_or((channels - 5) / 3);
        if channels != 5 + 3 * k || k == 0 {
            return Err(format!(
                "output {shape:?}: a pose layout has 5 + 3 x keypoints channels ({channels} is not, or does not match kpt_shape {kpt_shape:?})"
            ));
        }
        Layout::Pose { keypoints: k }
    } else {
        Layout::Detect { classes: channels - 4 }
    };
    Ok(OutputShape { layout, channels, anchors, anchors_first })
}

/// One keypoint, in image pixels; `visibility` is the model's score (0-1).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    pub visibility: f32,
}

/// A person found in a frame.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Detection {
    /// In image pixels, clamped to the image.
    pub bbox: BoxXyxy,
    pub score: f32,
    /// The class with the best score (detect layouts; 0 for pose).
    pub class: usize,
    /// Empty for a detect layout.
    pub keypoints: Vec<Keypoint>,
}

impl Detection {
    /// Keypoints at or above `threshold`; `None` without keypoints (a detect-only model).
    pub fn joints_visible(&self, threshold: f32) -> Option<usize> {
        (!self.keypoints.is_empty()).then(|| self.keypoints.iter().filter(|k| k.visibility >= threshold).count())
    }
}

/// Decoding settings.
#[derive(Clone, Debug, PartialEq)]
pub struct DecodeParams {
    pub score_threshold: f32,
    pub iou_threshold: f32,
    /// Detect layouts: the classes that are people (a COCO detector: `[0]`).
    pub person_classes: Vec<usize>,
    pub max_detections: usize,
    /// Boxes shorter than this (image pixels) are dropped: too small to re-identify.
    pub min_height_px: f32,
}

/// The people in one output tensor (`data`, of `shape`), mapped back through the letterbox.
pub fn decode(data: &[f32], shape: &OutputShape, lb: &Letterbox, p: &DecodeParams) -> Vec<Detection> {
    let (c_n, a_n) = (shape.channels, shape.anchors);
    debug_assert_eq!(data.len(), c_n * a_n);
    let at = |c: usize, a: usize| if shape.anchors_first { data[a * c_n + c] } else { data[c * a_n + a] };
    let mut found = Vec::new();
    for a in 0..a_n {
        let (score, class) = match shape.layout {
            Layout::Pose { .. } => (at(4, a), 0),
            Layout::Detect { .. } => {
                let mut best = (f32::NEG_INFINITY, 0);
                for &c in &p.person_classes {
                    if c + 4 < c_n {
                        let s = at(4 + c, a);
                        if s > best.0 {
                            best = (s, c);
                        }
                    }
                }
                best
            }
        };
        if score.is_nan() || score < p.score_threshold {
            continue;
        }
        let input_box = BoxXyxy::from_center(at(0, a), at(1, a), at(2, a), at(3, a));
        let bbox = lb.box_to_image(&input_box).clamp(lb.src_w, lb.src_h);
        if bbox.height().is_nan() || bbox.height() < p.min_height_px || bbox.width() <= 0.0 {
            continue;
        }
        let keypoints = match shape.layout {
            Layout::Pose { keypoints } => (0..keypoints)
                .map(|k| {
                    let (x, y) = lb.to_image(at(5 + 3 * k, a), at(6 + 3 * k, a));
                    Keypoint { x, y, visibility: at(7 + 3 * k, a) }
                })
                .collect(),
            Layout::Detect { .. } => Vec::new(),
        };
        found.push(Detection { bbox, score, class, keypoints });
    }
    nms(found, p.iou_threshold, p.max_detections)
}

/// Greedy non-maximum suppression over all classes (they are all people): best score first,
/// a box overlapping a kept one by more than `iou` is dropped. Ties keep the earlier box.
pub fn nms(mut dets: Vec<Detection>, iou: f32, max: usize) -> Vec<Detection> {
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Detection> = Vec::new();
    for d in dets {
        if kept.len() >= max {
            break;
        }
        if kept.iter().all(|k| k.bbox.iou(&d.bbox) <= iou) {
            kept.push(d);
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(x1: f32, y1: f32, x2: f32, y2: f32, score: f32) -> Detection {
        Detection { bbox: BoxXyxy { x1, y1, x2, y2 }, score, class: 0, keypoints: Vec::new() }
    }

    #[test]
    fn nms_keeps_the_best_of_each_overlapping_group() {
        let dets = vec![
            det(0.0, 0.0, 10.0, 20.0, 0.6),
            det(1.0, 0.0, 11.0, 20.0, 0.9), // overlaps the first (IoU 0.82): wins
            det(50.0, 50.0, 60.0, 70.0, 0.5),
            det(5.5, 0.0, 15.5, 20.0, 0.7), // IoU with the winner 0.38: kept
        ];
        let kept = nms(dets, 0.5, 10);
        let scores: Vec<f32> = kept.iter().map(|d| d.score).collect();
        assert_eq!(scores, vec![0.9, 0.7, 0.5]);
        assert_eq!(nms(kept.clone(), 0.3, 10).len(), 2, "at IoU 0.3 the third box goes too");
        assert_eq!(nms(kept, 0.5, 1).len(), 1, "the cap");
    }

    #[test]
    fn layouts_are_recognised_from_shape_and_metadata() {
        let pose = parse_layout(&[1, 56, 8400], LayoutChoice::Auto, None, None).unwrap();
        assert_eq!(pose.layout, Layout::Pose { keypoints: 17 });
        assert_eq!((pose.channels, pose.anchors, pose.anchors_first), (56, 8400, false));
        let det = parse_layout(&[1, 6, 8400], LayoutChoice::Auto, Some("detect"), None).unwrap();
        assert_eq!(det.layout, Layout::Detect { classes: 2 });
        let coco = parse_layout(&[1, 84, 2100], LayoutChoice::Auto, None, None).unwrap();
        assert_eq!(coco.layout, Layout::Detect { classes: 80 });
        let transposed = parse_layout(&[1, 8400, 56], LayoutChoice::Auto, Some("pose"), Some("[17, 3]")).unwrap();
        assert_eq!((transposed.layout, transposed.anchors_first), (Layout::Pose { keypoints: 17 }, true));
        // A 5-keypoint pose model (face landmarks) from its metadata.
        let five = parse_layout(&[-1, 20, 2100], LayoutChoice::Auto, Some("pose"), Some("[5, 3]")).unwrap();
        assert_eq!(five.layout, Layout::Pose { keypoints: 5 });
        // A 56-channel model that says it detects is a 52-class detector.
        let forced = parse_layout(&[1, 56, 8400], LayoutChoice::Auto, Some("detect"), None).unwrap();
        assert_eq!(forced.layout, Layout::Detect { classes: 52 });
        assert!(parse_layout(&[1, 57, 8400], LayoutChoice::Pose, None, None).is_err());
        assert!(parse_layout(&[1, 56, 8400], LayoutChoice::Auto, Some("pose"), Some("[16, 3]")).is_err());
        assert!(parse_layout(&[1, 4, 8400], LayoutChoice::Auto, None, None).is_err());
        assert!(parse_layout(&[1, 1000], LayoutChoice::Auto, None, None).is_err());
        assert!(parse_layout(&[1, -1, 8400], LayoutChoice::Auto, None, None).is_err());
    }

    /// A hand-built `[1, 56, 3]` pose output: two overlapping people and one below threshold.
    #[test]
    fn a_pose_output_decodes_to_people_with_joints() {
        let (c, a) = (56, 3);
        let mut t = vec![0f32; c * a];
        let mut put = |ch: usize, anchor: usize, v: f32| t[ch * a + anchor] = v;
        // Anchor 0: a person at (320, 320) 100 x 200 input pixels, score 0.9.
        // Anchor 1: nearly the same box, score 0.8 (suppressed). Anchor 2: score 0.1.
        for (anchor, cx, score) in [(0, 320.0, 0.9), (1, 322.0, 0.8), (2, 100.0, 0.1)] {
            put(0, anchor, cx);
            put(1, anchor, 320.0);
            put(2, anchor, 100.0);
            put(3, anchor, 200.0);
            put(4, anchor, score);
            for k in 0..17 {
                put(5 + 3 * k, anchor, cx);
                put(6 + 3 * k, anchor, 240.0 + 10.0 * k as f32);
                put(7 + 3 * k, anchor, if k < 12 { 0.9 } else { 0.2 });
            }
        }
        let shape = parse_layout(&[1, 56, 3], LayoutChoice::Auto, None, None).unwrap();
        // The image was 1280 x 720: scale 0.5, 140 px of padding on top.
        let lb = Letterbox::new(1280, 720, 640, 640);
        let p = DecodeParams {
            score_threshold: 0.25,
            iou_threshold: 0.5,
            person_classes: vec![0],
            max_detections: 100,
            min_height_px: 0.0,
        };
        let dets = decode(&t, &shape, &lb, &p);
        assert_eq!(dets.len(), 1, "{dets:?}");
        let d = &dets[0];
        assert_eq!(d.score, 0.9);
        assert_eq!(d.bbox, BoxXyxy { x1: 540.0, y1: 160.0, x2: 740.0, y2: 560.0 });
        assert_eq!(d.keypoints.len(), 17);
        assert_eq!((d.keypoints[0].x, d.keypoints[0].y), (640.0, 200.0));
        assert_eq!(d.joints_visible(0.5), Some(12));
        // Too short once mapped back (400 px high): dropped.
        assert!(decode(&t, &shape, &lb, &DecodeParams { min_height_px: 401.0, ..p.clone() }).is_empty());
    }

    #[test]
    fn a_detect_output_uses_the_person_classes() {
        // [1, 6, 2], channels-first: class 0 "normal", class 1 "fall", both people.
        let a = 2;
        let mut t = vec![0f32; 6 * a];
        for (anchor, cx, s0, s1) in [(0usize, 100.0f32, 0.1f32, 0.7f32), (1, 400.0, 0.05, 0.1)] {
            t[anchor] = cx;
            t[a + anchor] = 300.0;
            t[2 * a + anchor] = 50.0;
            t[3 * a + anchor] = 120.0;
            t[4 * a + anchor] = s0;
            t[5 * a + anchor] = s1;
        }
        let shape = parse_layout(&[1, 6, 2], LayoutChoice::Auto, Some("detect"), None).unwrap();
        let lb = Letterbox::new(640, 640, 640, 640);
        let mut p = DecodeParams {
            score_threshold: 0.3,
            iou_threshold: 0.5,
            person_classes: vec![0, 1],
            max_detections: 10,
            min_height_px: 0.0,
        };
        let dets = decode(&t, &shape, &lb, &p);
        assert_eq!(dets.len(), 1);
        assert_eq!((dets[0].class, dets[0].score, dets[0].joints_visible(0.5)), (1, 0.7, None));
        p.person_classes = vec![0];
        assert!(decode(&t, &shape, &lb, &p).is_empty(), "class 1 is not a person here");
        t[4 * a] = f32::NAN;
        p.person_classes = vec![0];
        assert!(decode(&t, &shape, &lb, &p).is_empty(), "a NaN score is no detection");
    }
}
