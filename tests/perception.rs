//! A daemon on camera input, free-running on the wall clock with the minimal model set: fed an
//! image folder it builds a gallery and shows it in its metrics; fed `sensor_msgs/Image` over
//! zenoh (the `rmw_zenoh` key) it takes rgb8/bgr8/mono8 and refuses and counts the rest.
//!
//! The embedder of the minimal set has random weights: identical crops give identical vectors,
//! which is what these tests rely on; its embeddings say nothing about who is who.

#![allow(clippy::unwrap_used)] // a test: a failed unwrap is a failed test
#![allow(clippy::disallowed_methods)] // waits bounded in wall time

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use swarm_reid_daemon::perception::model_cache;
use swarm_reid_e2e::{daemon, http_get, metric, promtool_check, scratch};

fn cache() -> PathBuf {
    let c = model_cache(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".."));
    for f in ["libonnxruntime.so", "person-detector.onnx", "embedder-random.onnx", "photos/guggenheim-bilbao.jpg"] {
        assert!(
            c.join(f).is_file(),
            "{} missing: run models/fetch.py minimal (scripts/test.sh does)",
            c.join(f).display()
        );
    }
    c
}

/// A camera daemon's config: the minimal set's detector (settings of models/README.md), the
/// random embedder (128-d), a gallery that promotes a class after 3 samples.
fn config(dir: &Path, source: &str) -> PathBuf {
    config_of(dir, 3, source, "")
}

fn config_of(dir: &Path, robot: u32, source: &str, extra: &str) -> PathBuf {
    let c = cache();
    let text = format!(
        r#"robot_id = {robot}
dim = 128
metrics_listen = "127.0.0.1:0"
log = "warn"

[source]
{source}

[pose]
x_m = 1.5
y_m = -2.0

[gallery]
min_classes = 1
min_class_size = 3

[perception]
onnx_runtime = "{ort}"
# Every frame a sample (the tests count them); one test sets an interval.
sample_every_secs = 0.0

[perception.detector]
model = "{det}"
person_classes = [0, 1]
score_threshold = 0.3
iou_threshold = 0.4

[perception.embedder]
model = "{emb}"

{extra}
"#,
        ort = c.join("libonnxruntime.so").display(),
        det = c.join("person-detector.onnx").display(),
        emb = c.join("embedder-random.onnx").display(),
    );
    let p = dir.join(format!("camera-{robot}.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

/// Start the daemon; its ready line.
fn start(config: &Path, extra: &[&str]) -> (std::process::Child, serde_json::Value) {
    try_start(config, extra).unwrap_or_else(|line| panic!("no ready line: {line:?}"))
}

/// Start the daemon: it and its ready line, or what it printed instead (it has exited).
fn try_start(config: &Path, extra: &[&str]) -> Result<(std::process::Child, serde_json::Value), String> {
    let mut child = Command::new(daemon())
        .arg("--config")
        .arg(config)
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let ready: serde_json::Value = serde_json::from_str(&line).unwrap_or(serde_json::Value::Null);
    if ready["ready"]["metrics_url"].is_string() {
        Ok((child, ready))
    } else {
        let _ = child.kill();
        let _ = child.wait();
        Err(line)
    }
}

/// Start the daemon listening on a free loopback port, with `extra`; it, its ready line and its
/// endpoint. If another process took the port first, the daemon exits without a ready line and
/// it is started again on another ([`swarm_reid_e2e::on_free_port`]).
fn start_listening(config: &Path, extra: &[&str]) -> (std::process::Child, serde_json::Value, String) {
    swarm_reid_e2e::on_free_port(|listen| {
        try_start(config, &[&["--listen", listen][..], extra].concat())
            .map(|(child, ready)| (child, ready, listen.to_string()))
    })
}

/// Poll the metrics page until `done` holds (at most `within`); the last page.
fn wait_page(url: &str, within: Duration, done: impl Fn(&str) -> bool) -> String {
    let t0 = Instant::now();
    loop {
        let page = http_get(url).unwrap();
        if done(&page) || t0.elapsed() > within {
            return page;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn stop(mut child: std::process::Child) {
    let pid = rustix::process::Pid::from_raw(child.id() as i32).unwrap();
    rustix::process::kill_process(pid, rustix::process::Signal::TERM).unwrap();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(10) {
        if let Some(s) = child.try_wait().unwrap() {
            assert!(s.success(), "{s}");
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    panic!("the daemon did not stop on SIGTERM");
}

#[test]
fn a_daemon_fed_an_image_folder_builds_a_gallery_and_shows_it_in_its_metrics() {
    let dir = scratch("camera-folder");
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let photo = cache().join("photos/guggenheim-bilbao.jpg");
    // Six frames of the same person, then one corrupt file (counted, skipped).
    for i in 0..6 {
        std::fs::copy(&photo, frames.join(format!("frame-{i:03}.jpg"))).unwrap();
    }
    std::fs::write(frames.join("frame-006.jpg"), b"\xff\xd8 not really a jpeg").unwrap();
    let source = format!("kind = \"images\"\nfolder = \"{}\"\nrate_hz = 10.0\nqueue = 8", frames.display());
    let (child, ready) = start(&config(&dir, &source), &["--snapshot-dir", dir.join("snap").to_str().unwrap()]);
    let url = ready["ready"]["metrics_url"].as_str().unwrap().to_string();
    let page = wait_page(&url, Duration::from_secs(90), |p| {
        metric(p, "swarmreid_frames_ingested_total", "") >= 6.0
            && metric(p, "swarmreid_frames_dropped_total", "reason=\"decode_error\"") >= 1.0
    });
    stop(child);
    assert_eq!(metric(&page, "swarmreid_frames_ingested_total", ""), 6.0, "{page}");
    assert_eq!(metric(&page, "swarmreid_frames_dropped_total", "reason=\"decode_error\""), 1.0);
    assert_eq!(metric(&page, "swarmreid_detections_total", ""), 6.0, "one person a frame");
    assert_eq!(metric(&page, "swarmreid_observations_ingested_total", ""), 6.0);
    assert_eq!(metric(&page, "swarmreid_gallery_classes", ""), 1.0, "one person, one class");
    assert!(metric(&page, "swarmreid_gallery_samples", "") >= 3.0);
    for stage in ["decode", "letterbox", "detector", "postprocess", "crops", "embedder", "gallery"] {
        let n = metric(&page, "swarmreid_perception_stage_seconds_count", &format!("stage=\"{stage}\""));
        assert_eq!(n, 6.0, "stage {stage} timed on every frame");
    }
    promtool_check(&page).unwrap();
    // The gallery outlives the daemon: the shutdown snapshot holds it.
    let snap = std::fs::read(dir.join("snap").join("robot-3.snapshot")).unwrap();
    assert!(!snap.is_empty());
}

#[test]
fn a_daemon_reads_ros2_images_over_zenoh_and_counts_what_it_refuses() {
    let dir = scratch("camera-ros2");
    let source =
        "kind = \"ros2\"\nros_domain = 0\ntopic = \"/robot3/camera/image_raw\"\nqueue = 8\nbeacon_every_secs = 0.1";
    // The pose follows a JSON key (the fixed x = 1.5 holds until its first message).
    let pose = ["--set", "pose.key=\"robot3/pose\"", "--set", "pose.format=\"json\""];
    let (child, ready, listen) = start_listening(&config(&dir, source), &pose);
    let url = ready["ready"]["metrics_url"].as_str().unwrap().to_string();
    // The photo, scaled down to keep messages small, as rgb8, bgr8 and mono8.
    let photo = image_small(&cache().join("photos/guggenheim-bilbao.jpg"));
    let (w, h) = (photo.width as u32, photo.height as u32);
    let bgr: Vec<u8> = photo.data.chunks(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
    let mono: Vec<u8> = photo.data.chunks(3).map(|p| ((p[0] as u32 + p[1] as u32 + p[2] as u32) / 3) as u8).collect();
    let messages = vec![
        image_msg(w, h, "rgb8", w * 3, &photo.data),
        image_msg(w, h, "bgr8", w * 3, &bgr),
        image_msg(w, h, "mono8", w, &mono),
        image_msg(w, h, "yuv422", w * 2, &vec![0; (w * h * 2) as usize]),
        b"\x00\x01\x00\x00 truncated".to_vec(),
    ];
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    rt.block_on(async {
        let s = session_to(std::slice::from_ref(&listen)).await;
        let publisher = matched_publisher(&s, IMAGE_KEY).await;
        for m in messages {
            publisher.put(m).await.unwrap();
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        // The beacons carry the fixed pose, then the one published on the pose key; a bad pose
        // is refused (counted) and the last good one stays.
        let beacons = s.declare_subscriber(swarm_reid_proto::keys::beacon(3)).await.unwrap();
        assert_eq!(next_x(&beacons).await, 1.5);
        s.put("robot3/pose", r#"{"x_m": 7.0, "y_m": 1.0, "heading_rad": 0.25}"#).await.unwrap();
        s.put("robot3/pose", "not a pose").await.unwrap();
        let t0 = Instant::now();
        while next_x(&beacons).await != 7.0 {
            assert!(t0.elapsed() < Duration::from_secs(10), "the pose from the key never reached a beacon");
        }
        s.close().await.unwrap();
    });
    let page = wait_page(&url, Duration::from_secs(60), |p| metric(p, "swarmreid_frames_ingested_total", "") >= 3.0);
    stop(child);
    assert_eq!(metric(&page, "swarmreid_frames_ingested_total", ""), 3.0, "{page}");
    assert_eq!(metric(&page, "swarmreid_frames_dropped_total", "reason=\"unsupported_encoding\""), 1.0);
    assert_eq!(metric(&page, "swarmreid_frames_dropped_total", "reason=\"malformed_cdr\""), 1.0);
    assert_eq!(metric(&page, "swarmreid_frames_dropped_total", "reason=\"queue_full\""), 0.0);
    assert!(metric(&page, "swarmreid_detections_total", "") >= 2.0, "the person in rgb8 and bgr8 at least");
    assert_eq!(metric(&page, "swarmreid_exchange_messages_total", "kind=\"pose\",result=\"malformed\""), 1.0);
}

/// The robot's software hears who the daemon saw: a people frame per camera frame (postcard
/// and JSON, the same), with boxes and decisions; and the identity queryable says when and
/// where an identity was last seen, answers nothing for one never seen and refuses a key
/// that names none.
#[test]
fn a_camera_daemon_publishes_its_people_and_answers_identity_queries() {
    use swarm_reid_proto::{ClassKey, Message, PeopleFrame, PersonDecision, keys};
    let dir = scratch("camera-people");
    let source = "kind = \"ros2\"\nros_domain = 0\ntopic = \"/robot3/camera/image_raw\"\nqueue = 8";
    let (child, ready, listen) = start_listening(&config(&dir, source), &[]);
    let url = ready["ready"]["metrics_url"].as_str().unwrap().to_string();
    let photo = image_small(&cache().join("photos/guggenheim-bilbao.jpg"));
    let (w, h) = (photo.width as u32, photo.height as u32);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let (frames, twins, replies) = rt.block_on(async {
        let s = session_to(std::slice::from_ref(&listen)).await;
        let people = s.declare_subscriber(keys::people(3)).await.unwrap();
        let json = s.declare_subscriber(keys::people_json(3)).await.unwrap();
        let publisher = matched_publisher(&s, IMAGE_KEY).await;
        // Five frames of one person: three seed the first class (min_class_size 3), two are
        // recognised.
        let (mut frames, mut twins) = (Vec::new(), Vec::new());
        for _ in 0..5 {
            publisher.put(image_msg(w, h, "rgb8", w * 3, &photo.data)).await.unwrap();
            match swarm_reid_proto::decode(&next_bytes(&people).await).unwrap() {
                Message::People(f) => frames.push(f),
                other => panic!("{other:?}"),
            }
            twins.push(serde_json::from_slice::<PeopleFrame>(&next_bytes(&json).await).unwrap());
        }
        let mut replies = Vec::new();
        for selector in [
            "swarm/3/identity/r3c0",
            "swarm/3/identity/r3c0?format=json",
            "swarm/3/identity/r7c7",
            "swarm/3/identity/someone",
        ] {
            let got = s.get(selector).await.unwrap();
            let mut answers = Vec::new();
            while let Ok(r) = got.recv_async().await {
                answers.push(
                    r.result()
                        .map(|s| s.payload().to_bytes().to_vec())
                        .map_err(|e| e.payload().try_to_string().unwrap_or_default().to_string()),
                );
            }
            replies.push(answers);
        }
        s.close().await.unwrap();
        (frames, twins, replies)
    });
    let page = wait_page(&url, Duration::from_secs(10), |p| {
        metric(p, "swarmreid_identity_queries_total", "result=\"malformed\"") >= 1.0
            && metric(p, "swarmreid_people_frames_total", "") >= 5.0
    });
    stop(child);
    assert_eq!(frames, twins, "the JSON twin carries the same frames");
    let seqs: Vec<u64> = frames.iter().map(|f| f.seq).collect();
    assert_eq!(seqs, [1, 2, 3, 4, 5]);
    let first_class = ClassKey { origin: 3, counter: 0 };
    for (i, f) in frames.iter().enumerate() {
        assert_eq!((f.robot, f.pose.x_m, f.pose.y_m), (3, 1.5, -2.0), "{f:?}");
        assert_eq!(f.people.len(), 1, "one person a frame: {f:?}");
        let p = &f.people[0];
        let [x1, y1, x2, y2] = p.bbox.expect("a camera frame's box");
        assert!(0.0 <= x1 && x1 < x2 && x2 <= w as f32 && 0.0 <= y1 && y1 < y2 && y2 <= h as f32, "{p:?}");
        assert_eq!(p.track, Some(1), "one person standing still: one track, confirmed on the first frame");
        if i < 3 {
            assert_eq!(p.decision, PersonDecision::Initialising { taken: true }, "frame {i}");
        } else {
            let PersonDecision::Accepted { class, swarm_id, confidence, .. } = p.decision else {
                panic!("frame {i}: {p:?}")
            };
            assert_eq!((class, swarm_id), (first_class, first_class));
            assert!((0.0..=1.0).contains(&confidence), "{confidence}");
        }
    }
    // r3c0, in postcard then JSON: seen last in frame 5, twice accepted, its class's size.
    let sighting = match &replies[0][..] {
        [Ok(bytes)] => match swarm_reid_proto::decode(bytes).unwrap() {
            Message::Sighting(s) => s,
            other => panic!("{other:?}"),
        },
        other => panic!("{other:?}"),
    };
    assert_eq!(
        (sighting.robot, sighting.swarm_id, sighting.class, sighting.sightings),
        (3, first_class, first_class, 2)
    );
    assert_eq!(sighting.seen_at_us, frames[4].now_us);
    assert_eq!(sighting.bbox, frames[4].people[0].bbox);
    assert!(sighting.class_size >= 3, "{sighting:?}");
    let [Ok(json)] = &replies[1][..] else { panic!("{:?}", replies[1]) };
    assert_eq!(serde_json::from_slice::<swarm_reid_proto::Sighting>(json).unwrap(), sighting);
    assert!(replies[2].is_empty(), "an identity never seen: no answer, {:?}", replies[2]);
    let [Err(why)] = &replies[3][..] else { panic!("{:?}", replies[3]) };
    assert!(why.contains("not a swarm id"), "{why}");
    for (result, n) in [("answered", 2.0), ("unknown_id", 1.0), ("malformed", 1.0)] {
        assert_eq!(metric(&page, "swarmreid_identity_queries_total", &format!("result=\"{result}\"")), n, "{page}");
    }
    assert_eq!(metric(&page, "swarmreid_people_frames_total", "result=\"published\""), 5.0);
    assert_eq!(metric(&page, "swarmreid_people_frames_total", "result=\"dropped\""), 0.0);
}

/// The same from software nobody here wrote: a client on Eclipse zenoh's own Python API
/// (`eclipse-zenoh`, the release of our zenoh; `scripts/test.sh` installs it) feeds the daemon
/// ROS 2 images, reads the people frames' JSON and asks the identity queryable, as a robot's
/// own program would.
#[test]
fn a_python_zenoh_client_sends_images_and_hears_who_the_daemon_saw() {
    use swarm_reid_proto::{ClassKey, PeopleFrame, PersonDecision, Sighting};
    let dir = scratch("python-client");
    let source = "kind = \"ros2\"\nros_domain = 0\ntopic = \"/robot3/camera/image_raw\"\nqueue = 8";
    let (child, _, listen) = start_listening(&config(&dir, source), &[]);
    let photo = image_small(&cache().join("photos/guggenheim-bilbao.jpg"));
    let (w, h) = (photo.width as u32, photo.height as u32);
    let image = dir.join("image.cdr");
    std::fs::write(&image, image_msg(w, h, "rgb8", w * 3, &photo.data)).unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/zenoh_client.py");
    let out = Command::new("python3").arg(script).arg(&listen).arg("3").arg(IMAGE_KEY).arg(&image).arg("5").output();
    stop(child);
    let out = out.unwrap();
    assert!(out.status.success(), "the Python client: {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let frames: Vec<PeopleFrame> = serde_json::from_value(v["frames"].clone()).unwrap();
    assert_eq!(frames.iter().map(|f| f.seq).collect::<Vec<_>>(), [1, 2, 3, 4, 5]);
    // Three frames seed the first class (min_class_size 3), the last two are recognised.
    let first_class = ClassKey { origin: 3, counter: 0 };
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.people.len(), 1, "frame {i}: {f:?}");
        match (i, &f.people[0].decision) {
            (0..3, PersonDecision::Initialising { taken: true }) => {}
            (3.., PersonDecision::Accepted { swarm_id, .. }) if *swarm_id == first_class => {}
            (_, other) => panic!("frame {i}: {other:?}"),
        }
    }
    assert_eq!(v["identity"], "r3c0");
    let answers = v["sighting"].as_array().unwrap();
    assert_eq!(answers.len(), 1, "{answers:?}");
    let sighting: Sighting = serde_json::from_value(answers[0]["ok"].clone()).unwrap();
    assert_eq!((sighting.robot, sighting.swarm_id, sighting.sightings), (3, first_class, 2));
    assert_eq!(sighting.seen_at_us, frames[4].now_us);
    assert_eq!(sighting.bbox, frames[4].people[0].bbox);
    assert_eq!(v["unseen_replies"], 0, "an identity never seen: no answer");
}

/// With `sample_every_secs`, a person the tracker follows gives one sample per interval: six
/// frames of one standing person, one sample.
#[test]
fn a_tracked_person_gives_one_sample_per_interval() {
    let dir = scratch("camera-sampling");
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let photo = cache().join("photos/guggenheim-bilbao.jpg");
    for i in 0..6 {
        std::fs::copy(&photo, frames.join(format!("frame-{i:03}.jpg"))).unwrap();
    }
    let source = format!("kind = \"images\"\nfolder = \"{}\"\nrate_hz = 10.0\nqueue = 8", frames.display());
    let (child, ready) = start(&config(&dir, &source), &["--set", "perception.sample_every_secs=60.0"]);
    let url = ready["ready"]["metrics_url"].as_str().unwrap().to_string();
    // The people frames go out from their own task, after the frame is ingested: wait for the
    // sixth to be told (published, dropped or failed: the sum over the results), not only
    // ingested.
    let page = wait_page(&url, Duration::from_secs(90), |p| {
        metric(p, "swarmreid_frames_ingested_total", "") >= 6.0 && metric(p, "swarmreid_people_frames_total", "") >= 6.0
    });
    stop(child);
    assert_eq!(metric(&page, "swarmreid_frames_ingested_total", ""), 6.0, "{page}");
    assert_eq!(metric(&page, "swarmreid_detections_total", ""), 6.0);
    assert_eq!(metric(&page, "swarmreid_observations_ingested_total", ""), 1.0, "one track, one sample");
    assert_eq!(metric(&page, "swarmreid_people_frames_total", "result=\"published\""), 6.0, "every frame told");
}

/// `[output.ros2]`: each frame's people as `vision_msgs/Detection2DArray` in CDR on the topic's
/// `rmw_zenoh` key, with `rmw_zenoh`'s attachment; `rosbags` (an independent CDR
/// implementation, vision_msgs registered from its .msg text) decodes what was published field
/// by field, agrees on the type hash in the key, and decodes the golden bytes beside the test.
#[test]
fn the_ros2_output_publishes_detections_that_rosbags_decodes() {
    use swarm_reid_daemon::output::ros2;
    use swarm_reid_proto::{Message, PersonDecision, keys};
    let dir = scratch("camera-ros2-out");
    let source = "kind = \"ros2\"\nros_domain = 0\ntopic = \"/robot3/camera/image_raw\"\nqueue = 8";
    let (child, _, listen) = start_listening(&config(&dir, source), &["--set", "output.ros2.topic=\"/robot3/people\""]);
    let photo = image_small(&cache().join("photos/guggenheim-bilbao.jpg"));
    let (w, h) = (photo.width as u32, photo.height as u32);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let (samples, frames) = rt.block_on(async {
        let s = session_to(std::slice::from_ref(&listen)).await;
        let ros = s.declare_subscriber("0/robot3/people/vision_msgs::msg::dds_::Detection2DArray_/*").await.unwrap();
        let people = s.declare_subscriber(keys::people(3)).await.unwrap();
        let publisher = matched_publisher(&s, IMAGE_KEY).await;
        let (mut samples, mut frames) = (Vec::new(), Vec::new());
        for _ in 0..4 {
            publisher.put(image_msg(w, h, "rgb8", w * 3, &photo.data)).await.unwrap();
            let got = tokio::time::timeout(Duration::from_secs(30), ros.recv_async())
                .await
                .expect("a detection array")
                .unwrap();
            let attachment = got.attachment().map(|a| a.to_bytes().to_vec()).unwrap_or_default();
            samples.push((got.key_expr().to_string(), got.payload().to_bytes().to_vec(), attachment));
            match swarm_reid_proto::decode(&next_bytes(&people).await).unwrap() {
                Message::People(f) => frames.push(f),
                other => panic!("{other:?}"),
            }
        }
        s.close().await.unwrap();
        (samples, frames)
    });
    stop(child);
    // The attachment: sequence numbers from 1, a source timestamp, one gid.
    for (i, (key, _, a)) in samples.iter().enumerate() {
        assert_eq!(key, &ros2::Ros2Output { topic: "/robot3/people".into(), ..Default::default() }.key());
        assert_eq!((a.len(), a[16]), (33, 16), "{a:?}");
        assert_eq!(i64::from_le_bytes(a[..8].try_into().unwrap()), i as i64 + 1);
        assert!(i64::from_le_bytes(a[8..16].try_into().unwrap()) > 1_700_000_000_000_000_000);
        assert_eq!(a[17..], samples[0].2[17..], "one publisher gid");
    }
    // rosbags decodes the live messages and the golden bytes.
    let golden = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("ros2/one_person.cdr");
    assert_eq!(std::fs::read(&golden).unwrap(), golden_frame(), "the encoder still writes the golden bytes");
    let mut files = vec![golden.clone()];
    for (i, (_, payload, _)) in samples.iter().enumerate() {
        let f = dir.join(format!("detections-{i}.cdr"));
        std::fs::write(&f, payload).unwrap();
        files.push(f);
    }
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new("python3")
        .arg(root.join("tools/ros2_decode.py"))
        .arg(root.join("ros2/vision_msgs"))
        .args(&files)
        .output()
        .unwrap();
    assert!(out.status.success(), "rosbags (scripts/test.sh installs it): {}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["hash"], ros2::DETECTION_2D_ARRAY_HASH, "the key's type hash is the one rosbags computes");
    let g = &v["messages"][0];
    assert_eq!(
        (g["sec"].as_i64(), g["nanosec"].as_i64(), g["frame_id"].as_str()),
        (Some(1), Some(500_000_000), Some("cam"))
    );
    let d = &g["detections"][0];
    assert_eq!((d["id"].as_str(), d["frame_id"].as_str()), (Some("r0c5"), Some("cam")));
    assert_eq!(d["results"][0]["class_id"], "person");
    assert_eq!((d["results"][0]["score"].as_f64(), d["results"][0]["orientation_w"].as_f64()), (Some(0.75), Some(1.0)));
    assert_eq!(d["center"], serde_json::json!([20.0, 40.0, 0.0]));
    assert_eq!(d["size"], serde_json::json!([20.0, 40.0]));
    for (m, f) in v["messages"].as_array().unwrap()[1..].iter().zip(&frames) {
        // The image's header: its stamp and frame (image_msg writes 1765000000 s, "camera").
        assert_eq!(
            (m["sec"].as_i64(), m["nanosec"].as_i64(), m["frame_id"].as_str()),
            (Some(1_765_000_000), Some(0), Some("camera"))
        );
        let dets = m["detections"].as_array().unwrap();
        assert_eq!(dets.len(), f.people.len());
        for (d, p) in dets.iter().zip(&f.people) {
            let [x1, y1, x2, y2] = p.bbox.unwrap().map(f64::from);
            let center = d["center"].as_array().unwrap();
            assert!(
                (center[0].as_f64().unwrap() - (x1 + x2) / 2.0).abs() < 1e-3
                    && (center[1].as_f64().unwrap() - (y1 + y2) / 2.0).abs() < 1e-3
            );
            assert!(
                (d["size"][0].as_f64().unwrap() - (x2 - x1)).abs() < 1e-3
                    && (d["size"][1].as_f64().unwrap() - (y2 - y1)).abs() < 1e-3
            );
            match p.decision {
                PersonDecision::Accepted { swarm_id, confidence, .. } => {
                    assert_eq!(d["id"].as_str(), Some(swarm_id.to_string().as_str()));
                    assert_eq!(d["results"][0]["score"].as_f64(), Some(f64::from(confidence)));
                }
                _ => assert_eq!((d["id"].as_str(), d["results"][0]["score"].as_f64()), (Some(""), Some(0.0))),
            }
        }
    }
    assert!(matches!(frames[3].people[0].decision, PersonDecision::Accepted { .. }), "{:?}", frames[3]);
}

/// The golden frame: one person accepted as r0c5 with confidence 0.75, box (10, 20)-(30, 60),
/// stamped 1.5 s, frame `cam`.
fn golden_frame() -> Vec<u8> {
    use swarm_reid_proto::{ClassKey, PeopleFrame, Person, PersonDecision, Pose};
    let person = Person {
        observation: 1,
        bbox: Some([10.0, 20.0, 30.0, 60.0]),
        keypoints: vec![],
        joints_visible: 17,
        track: Some(1),
        decision: PersonDecision::Accepted {
            class: ClassKey { origin: 1, counter: 2 },
            swarm_id: ClassKey { origin: 0, counter: 5 },
            confidence: 0.75,
            stored: true,
        },
    };
    let frame = PeopleFrame { robot: 1, seq: 1, now_us: 0, pose: Pose::default(), people: vec![person] };
    swarm_reid_daemon::output::ros2::detections(
        &frame,
        &swarm_reid_daemon::output::ros2::Stamp { ns: 1_500_000_000, frame_id: "cam".into() },
    )
}

/// `sensor_msgs/CompressedImage` (image_transport's `<topic>/compressed`): jpeg and png frames
/// are taken; an unsupported format, a corrupt jpeg and a truncated message are refused and
/// counted by reason.
#[test]
fn a_daemon_takes_compressed_ros2_images_and_counts_what_it_refuses() {
    let dir = scratch("camera-compressed");
    let source = "kind = \"ros2\"\nros_domain = 0\ntopic = \"/robot3/camera/image_raw/compressed\"\nqueue = 8";
    let (child, ready, listen) = start_listening(&config(&dir, source), &[]);
    let url = ready["ready"]["metrics_url"].as_str().unwrap().to_string();
    let jpeg = std::fs::read(cache().join("photos/guggenheim-bilbao.jpg")).unwrap();
    let small = image_small(&cache().join("photos/guggenheim-bilbao.jpg"));
    let mut png = Vec::new();
    image::RgbImage::from_raw(small.width as u32, small.height as u32, small.data.clone())
        .unwrap()
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let mut truncated = compressed_msg("jpeg", &jpeg);
    truncated.truncate(100);
    let messages = [
        compressed_msg("jpeg", &jpeg),
        compressed_msg("rgb8; png compressed rgb8", &png),
        compressed_msg("h264", &jpeg),
        compressed_msg("jpeg", b"\xff\xd8 not really a jpeg"),
        truncated,
    ];
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    rt.block_on(async {
        let s = session_to(std::slice::from_ref(&listen)).await;
        let key = "0/robot3/camera/image_raw/compressed/sensor_msgs::msg::dds_::CompressedImage_/RIHS01_0000";
        let publisher = matched_publisher(&s, key).await;
        for m in messages {
            publisher.put(m).await.unwrap();
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        s.close().await.unwrap();
    });
    let page = wait_page(&url, Duration::from_secs(60), |p| {
        metric(p, "swarmreid_frames_ingested_total", "") >= 2.0
            && metric(p, "swarmreid_frames_dropped_total", "reason=\"decode_error\"") >= 1.0
    });
    stop(child);
    assert_eq!(metric(&page, "swarmreid_frames_ingested_total", ""), 2.0, "the jpeg and the png:\n{page}");
    assert!(metric(&page, "swarmreid_detections_total", "") >= 2.0, "the person in both");
    for (reason, n) in
        [("unsupported_encoding", 1.0), ("decode_error", 1.0), ("malformed_cdr", 1.0), ("queue_full", 0.0)]
    {
        assert_eq!(metric(&page, "swarmreid_frames_dropped_total", &format!("reason=\"{reason}\"")), n, "{reason}");
    }
}

/// `sensor_msgs/msg/CompressedImage` in little-endian CDR.
fn compressed_msg(format: &str, data: &[u8]) -> Vec<u8> {
    let mut w = swarm_reid_daemon::ingest::cdr::Writer::new(true);
    w.u32(1_765_000_000);
    w.u32(0);
    w.string("camera");
    w.string(format);
    w.bytes(data);
    w.finish()
}

#[test]
fn under_load_the_frame_queue_drops_the_oldest_frames_and_counts_them() {
    let dir = scratch("camera-load");
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let photo = cache().join("photos/guggenheim-bilbao.jpg");
    for i in 0..20 {
        std::fs::copy(&photo, frames.join(format!("{i:02}.jpg"))).unwrap();
    }
    // 200 frames a second into a queue of 2, against a detector that takes tens of ms a frame.
    let source = format!("kind = \"images\"\nfolder = \"{}\"\nrate_hz = 200.0\nqueue = 2", frames.display());
    let (child, ready) = start(&config(&dir, &source), &[]);
    let url = ready["ready"]["metrics_url"].as_str().unwrap().to_string();
    let accounted = |p: &str| {
        metric(p, "swarmreid_frames_ingested_total", "")
            + metric(p, "swarmreid_frames_dropped_total", "reason=\"queue_full\"")
    };
    let page = wait_page(&url, Duration::from_secs(60), |p| accounted(p) >= 20.0);
    stop(child);
    assert_eq!(accounted(&page), 20.0, "every frame processed or counted as dropped:\n{page}");
    let dropped = metric(&page, "swarmreid_frames_dropped_total", "reason=\"queue_full\"");
    assert!(dropped >= 5.0, "only {dropped} of 20 frames dropped at 200 Hz");
    assert!(metric(&page, "swarmreid_frames_ingested_total", "") >= 2.0);
}

#[test]
fn two_camera_daemons_meet_and_exchange_on_the_wall_clock() {
    let dir = scratch("camera-pair");
    let photo = cache().join("photos/guggenheim-bilbao.jpg");
    let mut endpoints = Vec::new();
    let mut started = Vec::new();
    for robot in [3u32, 4] {
        let frames = dir.join(format!("frames-{robot}"));
        std::fs::create_dir_all(&frames).unwrap();
        for i in 0..5 {
            std::fs::copy(&photo, frames.join(format!("{i}.jpg"))).unwrap();
        }
        // The frames over and over: the people frames after the meeting show the swarm id the
        // two agreed on.
        let source = format!(
            "kind = \"images\"\nfolder = \"{}\"\nrate_hz = 5.0\nrepeat = true\nqueue = 8\nbeacon_every_secs = 0.2",
            frames.display()
        );
        let node = "[node]\nexchange_period_secs = 0.5\npeer_timeout_secs = 3.0";
        let cfg = config_of(&dir, robot, &source, node);
        // Each listens on a port of its own; robot 4 dials robot 3 (one side dials).
        let connect: Vec<&str> = endpoints.first().map(|e: &String| vec!["--connect", e.as_str()]).unwrap_or_default();
        let (child, ready, listen) = start_listening(&cfg, &connect);
        started.push((child, ready));
        endpoints.push(listen);
    }
    let urls: Vec<String> =
        started.iter().map(|(_, r)| r["ready"]["metrics_url"].as_str().unwrap().to_string()).collect();
    let pages: Vec<String> = urls
        .iter()
        .map(|u| {
            // Met, and either offered something or merged something: a robot whose gallery
            // holds only what the other sent it has nothing the other lacks, and sends nothing.
            wait_page(u, Duration::from_secs(60), |p| {
                metric(p, "swarmreid_frames_ingested_total", "") >= 5.0
                    && metric(p, "swarmreid_meetings_total", "") >= 1.0
                    && metric(p, "swarmreid_gallery_classes", "") == 1.0
                    && (metric(p, "swarmreid_merged_samples_total", "") >= 1.0
                        || metric(
                            p,
                            "swarmreid_exchange_messages_total",
                            "direction=\"out\",kind=\"offer\",result=\"ok\"",
                        ) >= 1.0)
            })
        })
        .collect();
    // Both publish the person under one swarm id: the smaller class key of the two.
    let agreed = last_swarm_ids(&endpoints, &[3, 4], Duration::from_secs(30), |ids| {
        ids.len() == 2 && ids.values().all(|k| Some(k) == ids.get(&3))
    });
    for (child, _) in started {
        stop(child);
    }
    assert_eq!(agreed.len(), 2, "{agreed:?}");
    assert!(agreed.values().all(|k| k.origin == 3), "one swarm id, robot 3's (the smaller): {agreed:?}");
    let offered: f64 = pages
        .iter()
        .map(|p| metric(p, "swarmreid_exchange_messages_total", "direction=\"out\",kind=\"offer\",result=\"ok\""))
        .sum();
    let merged: f64 = pages.iter().map(|p| metric(p, "swarmreid_merged_samples_total", "")).sum();
    assert!(offered >= 1.0 && merged >= 1.0, "offers {offered}, merged {merged}:\n{}", pages.join("\n"));
    for (robot, page) in [3, 4].iter().zip(&pages) {
        assert!(metric(page, "swarmreid_meetings_total", "") >= 1.0, "robot {robot} met no one:\n{page}");
        assert_eq!(
            metric(page, "swarmreid_gallery_classes", ""),
            1.0,
            "robot {robot}: the same person seen and heard of"
        );
    }
}

/// A ROS 2 publisher's key of `/robot3/camera/image_raw`: the type hash in the last chunk.
const IMAGE_KEY: &str = "0/robot3/camera/image_raw/sensor_msgs::msg::dds_::Image_/RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47";

/// A publisher on `key`, once the daemon's subscriber matches it (at most 10 s).
async fn matched_publisher(s: &zenoh::Session, key: &'static str) -> zenoh::pubsub::Publisher<'static> {
    // Blocking, not zenoh's default of dropping under congestion: once, with the whole suite on
    // two cores, one of five frames went missing (the daemon had ingested and published 4), and
    // the test's own put is the likelier loss (an image, not a 62-byte people frame).
    let publisher = s.declare_publisher(key).congestion_control(zenoh::qos::CongestionControl::Block).await.unwrap();
    let t0 = Instant::now();
    while !publisher.matching_status().await.unwrap().matching() {
        assert!(t0.elapsed() < Duration::from_secs(10), "the daemon's subscriber never matched");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    publisher
}

/// A test's own zenoh peer, dialling `endpoints` (the daemons never dial it).
async fn session_to(endpoints: &[String]) -> zenoh::Session {
    let mut zc = zenoh::Config::default();
    zc.insert_json5("mode", r#""peer""#).unwrap();
    zc.insert_json5("listen/endpoints", r#"["tcp/127.0.0.1:0"]"#).unwrap();
    zc.insert_json5("connect/endpoints", &serde_json::to_string(endpoints).unwrap()).unwrap();
    zc.insert_json5("scouting/multicast/enabled", "false").unwrap();
    zc.insert_json5("scouting/gossip/enabled", "false").unwrap();
    zenoh::open(zc).await.unwrap()
}

/// Watch the people frames of `robots` until `done` holds of each robot's latest accepted
/// swarm id (at most `within`); those ids.
fn last_swarm_ids(
    endpoints: &[String],
    robots: &[u32],
    within: Duration,
    done: impl Fn(&std::collections::BTreeMap<u32, swarm_reid_proto::ClassKey>) -> bool,
) -> std::collections::BTreeMap<u32, swarm_reid_proto::ClassKey> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    rt.block_on(async {
        let s = session_to(endpoints).await;
        let sub = s.declare_subscriber(swarm_reid_proto::keys::PEOPLE_ALL).await.unwrap();
        let mut last = std::collections::BTreeMap::new();
        let t0 = Instant::now();
        while t0.elapsed() < within && !done(&last) {
            let Ok(Ok(sample)) = tokio::time::timeout(Duration::from_secs(1), sub.recv_async()).await else { continue };
            let Ok(swarm_reid_proto::Message::People(f)) = swarm_reid_proto::decode(&sample.payload().to_bytes())
            else {
                panic!("not a people frame on {}", sample.key_expr())
            };
            assert!(robots.contains(&f.robot), "{f:?}");
            for p in &f.people {
                if let swarm_reid_proto::PersonDecision::Accepted { swarm_id, .. } = p.decision {
                    last.insert(f.robot, swarm_id);
                }
            }
        }
        s.close().await.unwrap();
        last
    })
}

type Beacons = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// The payload of the next sample on `sub` (within 30 s).
async fn next_bytes(sub: &Beacons) -> Vec<u8> {
    let got = tokio::time::timeout(Duration::from_secs(30), sub.recv_async()).await;
    got.expect("a sample within 30 s").unwrap().payload().to_bytes().to_vec()
}

/// The x of the next beacon on `beacons` (within 5 s).
async fn next_x(beacons: &Beacons) -> f64 {
    let sample = tokio::time::timeout(Duration::from_secs(5), beacons.recv_async()).await.unwrap().unwrap();
    match swarm_reid_proto::decode(&sample.payload().to_bytes()).unwrap() {
        swarm_reid_proto::Message::Beacon(b) => b.pose.x_m,
        other => panic!("{other:?} on the beacon key"),
    }
}

/// The photo at a quarter of its size (nearest pixel: the tests need a person, not quality).
fn image_small(path: &Path) -> swarm_reid_daemon::perception::frame::Rgb {
    use swarm_reid_daemon::perception::frame::Rgb;
    let full = Rgb::decode(&std::fs::read(path).unwrap()).unwrap();
    let (w, h) = (full.width / 2, full.height / 2);
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let i = ((2 * y) * full.width + 2 * x) * 3;
            data.extend_from_slice(&full.data[i..i + 3]);
        }
    }
    Rgb::new(w, h, data).unwrap()
}

/// `sensor_msgs/msg/Image` in little-endian CDR, as a ROS 2 publisher writes it.
fn image_msg(w: u32, h: u32, encoding: &str, step: u32, data: &[u8]) -> Vec<u8> {
    let mut b = vec![0u8, 1, 0, 0];
    let align = |b: &mut Vec<u8>, n: usize| {
        while !(b.len() - 4).is_multiple_of(n) {
            b.push(0);
        }
    };
    let u32_ = |b: &mut Vec<u8>, v: u32| {
        align(b, 4);
        b.extend(v.to_le_bytes());
    };
    let string = |b: &mut Vec<u8>, s: &str| {
        u32_(b, s.len() as u32 + 1);
        b.extend(s.as_bytes());
        b.push(0);
    };
    u32_(&mut b, 1_765_000_000);
    u32_(&mut b, 0);
    string(&mut b, "camera");
    u32_(&mut b, h);
    u32_(&mut b, w);
    string(&mut b, encoding);
    b.push(0);
    u32_(&mut b, step);
    u32_(&mut b, data.len() as u32);
    b.extend(data);
    b
}
