//! The built-in emotion model on real faces (fixtures fetched by `scripts/setup.sh`), checked
//! against an independent numpy forward pass of the same weights.

use std::path::{Path, PathBuf};
use std::process::Command;

use blendlab_perception::emotion::EmotionModel;
use blendlab_perception::emotion::mini_xception::MiniXception;
use blendlab_perception::emotion::preprocess::PaddedFrame;
use blendlab_perception::haar::{DEFAULT_HAAR_CASCADE, HaarDetector, read_image};
use blendlab_perception::pipeline::Perceiver;
use blendlab_perception::source::{Frame, FrameSource, ImageDirSource};
use blendlab_perception::tracker::{FaceTracker, TrackerSettings};
use opencv::core::{CV_8UC3, Mat, Scalar};
use opencv::prelude::*;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn fixture(name: &str) -> PathBuf {
    let path = repo().join(".fixtures").join(name);
    assert!(path.is_file(), "{} is missing: run scripts/setup.sh", path.display());
    path
}

fn model() -> MiniXception {
    MiniXception::load(&fixture("models/fer_emotion_model.hdf5"), tch::Device::Cpu).expect("model")
}

fn perceiver() -> Perceiver {
    let haar = HaarDetector::open(Path::new(DEFAULT_HAAR_CASCADE)).expect("cascade");
    Perceiver::new(FaceTracker::new(haar, TrackerSettings::per_image()), Box::new(model()))
}

fn frame(image: Mat) -> Frame {
    Frame { image, index: 0, captured_at: std::time::SystemTime::now(), path: None }
}

#[test]
fn real_faces_give_the_expressions_they_show() {
    let mut p = perceiver();
    let happy = p.process(&frame(read_image(&fixture("faces/astronaut.png")).expect("read"))).expect("astronaut");
    let probs = happy.probs.expect("a face in astronaut.png");
    assert!(probs.get("happy").unwrap_or(0.0) > 0.9, "astronaut: {probs:?}");
    let neutral =
        p.process(&frame(read_image(&fixture("faces/grace_hopper_512x512.jpg")).expect("read"))).expect("grace");
    let probs = neutral.probs.expect("a face in grace_hopper_512x512.jpg");
    assert!(probs.get("neutral").unwrap_or(0.0) > 0.9, "grace hopper: {probs:?}");
    let sum: f32 = probs.0.iter().sum();
    assert!((sum - 1.0).abs() < 1e-4, "a softmax sums to 1: {sum}");
}

#[test]
fn an_image_without_a_face_says_so_and_carries_no_vector() {
    let mut p = perceiver();
    // A generated pattern: stripes and a gradient, nothing like a face.
    let mut image = Mat::new_rows_cols_with_default(480, 640, CV_8UC3, Scalar::all(0.0)).expect("mat");
    for y in 0..480 {
        for x in 0..640 {
            let v = image.at_2d_mut::<opencv::core::Vec3b>(y, x).expect("pixel");
            *v = opencv::core::Vec3b::from([((x / 16) % 2 * 200) as u8, (y / 2) as u8, 90]);
        }
    }
    let sample = p.process(&frame(image)).expect("process");
    assert!(sample.face.is_none() && sample.probs.is_none(), "{sample:?}");
    let json = serde_json::to_value(&sample).expect("json");
    assert!(json["face"].is_null() && json["probs"].is_null(), "{json}");
}

#[test]
fn the_tch_model_agrees_with_an_independent_numpy_forward_pass() {
    let python = repo().join(".venv/bin/python");
    assert!(python.is_file(), "{} is missing: run scripts/setup.sh", python.display());
    let mut haar = HaarDetector::open(Path::new(DEFAULT_HAAR_CASCADE)).expect("cascade");
    let mut model = model();
    let mut crops = Vec::new();
    for name in ["faces/astronaut.png", "faces/grace_hopper_512x512.jpg"] {
        let image = read_image(&fixture(name)).expect("read");
        let face = haar.detect(&image).expect("detect").into_iter().next().expect("a face");
        let padded = PaddedFrame::new(&image, false).expect("pad");
        crops.push(padded.crop(face, model.input()).expect("crop"));
        // The same face shifted and shrunk: a second, different crop of a real face.
        let shifted = blendlab_perception::haar::FaceBox {
            x: face.x + 9,
            y: face.y - 5,
            width: face.width - 14,
            height: face.height - 10,
        };
        crops.push(padded.crop(shifted, model.input()).expect("crop"));
    }
    let ours = model.predict(&crops).expect("predict");
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("crops.f32");
    let bytes: Vec<u8> = crops.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&input, bytes).expect("write");
    let out = Command::new(&python)
        .arg(repo().join("scripts/dev/fer_reference.py"))
        .arg(fixture("models/fer_emotion_model.hdf5"))
        .arg(&input)
        .arg(crops.len().to_string())
        .output()
        .expect("python runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let reference: Vec<Vec<f64>> = serde_json::from_slice(&out.stdout).expect("json");
    let mut worst = 0.0_f64;
    for (a, b) in ours.iter().zip(&reference) {
        for (x, y) in a.0.iter().zip(b) {
            worst = worst.max((f64::from(*x) - y).abs());
        }
    }
    assert_eq!(reference.len(), 4);
    assert!(worst <= 1e-4, "max |tch - numpy| = {worst}");
    eprintln!("max |tch - numpy| over {} real face crops: {worst:.2e}", crops.len());
}

#[test]
fn a_directory_of_images_is_read_in_name_order_and_bad_input_is_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::copy(fixture("faces/astronaut.png"), dir.path().join("b.png")).expect("copy");
    std::fs::copy(fixture("faces/grace_hopper_512x512.jpg"), dir.path().join("a.jpg")).expect("copy");
    std::fs::write(dir.path().join("notes.txt"), "not an image").expect("write");
    let mut source = ImageDirSource::open(dir.path()).expect("open");
    assert_eq!(source.len(), 2);
    let first = source.next_frame().expect("read").expect("a frame");
    assert!(first.path.as_ref().is_some_and(|p| p.ends_with("a.jpg")));
    std::fs::write(dir.path().join("c.png"), "broken").expect("write");
    let mut source = ImageDirSource::open(dir.path()).expect("open");
    source.next_frame().expect("a");
    source.next_frame().expect("b");
    let err = source.next_frame().expect_err("c.png is not an image");
    assert!(err.to_string().contains("c.png"), "{err}");
    let err = ImageDirSource::open(&dir.path().join("nowhere")).expect_err("missing dir");
    assert!(err.to_string().contains("nowhere"), "{err}");
    let err = MiniXception::load(&dir.path().join("notes.txt"), tch::Device::Cpu).expect_err("not hdf5");
    assert!(err.to_string().contains("notes.txt"), "{err}");
}

#[test]
fn a_source_that_stalls_mid_run_is_reported_retried_and_never_crashes_the_caller() {
    use blendlab_perception::pipeline::{PerceptionEvent, RetrySettings, run};
    use blendlab_perception::source::{MemorySource, Scripted};
    let face = read_image(&fixture("faces/grace_hopper_512x512.jpg")).expect("read");
    let items = vec![
        Scripted::Frame(face.clone()),
        Scripted::Fail,
        Scripted::Fail,
        Scripted::Frame(face.clone()),
        Scripted::Fail,
        Scripted::Fail,
        Scripted::Fail,
        Scripted::Frame(face),
    ];
    let mut source = MemorySource::new(items);
    let mut p = perceiver();
    let retry = RetrySettings { max_attempts: 2, backoff: std::time::Duration::from_millis(1) };
    let mut events = Vec::new();
    let summary = run(&mut source, &mut p, retry, None, |e| events.push(e)).expect("run");
    let kinds: Vec<&str> = events
        .iter()
        .map(|e| match e {
            PerceptionEvent::Sample(_) => "sample",
            PerceptionEvent::SourceStalled { .. } => "stalled",
            PerceptionEvent::SourceRecovered { .. } => "recovered",
            PerceptionEvent::SourceLost { .. } => "lost",
        })
        .collect();
    assert_eq!(kinds, ["sample", "stalled", "stalled", "recovered", "sample", "stalled", "stalled", "lost"]);
    assert!(summary.source_lost && summary.frames == 2 && summary.stalls == 5, "{summary:?}");
    assert_eq!(source.reopen_count, 4, "every stall within the attempts re-opens the source");
}

#[test]
fn the_tracker_follows_a_moving_face_with_few_full_detections() {
    use blendlab_perception::bench::{measure, moving_face_video};
    let photo = read_image(&fixture("faces/astronaut.png")).expect("read");
    let mut haar = HaarDetector::open(Path::new(DEFAULT_HAAR_CASCADE)).expect("cascade");
    let video = moving_face_video(&photo, &mut haar, 90).expect("video");
    let haar = HaarDetector::open(Path::new(DEFAULT_HAAR_CASCADE)).expect("cascade");
    let mut p = Perceiver::new(FaceTracker::new(haar, TrackerSettings::default()), Box::new(model()));
    let report = measure(&mut p, &video).expect("measure");
    assert!(report.face_found_fraction >= 0.95, "{report:?}");
    assert!(report.full_detection_frames <= 90 / 10, "tracking, not detecting every frame: {report:?}");
}

#[test]
fn a_torchscript_export_of_the_model_runs_through_the_torchscript_backend() {
    use blendlab_perception::emotion::external::TorchScriptModel;
    let reference = model();
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("fer.pt");
    let example = tch::Tensor::zeros([1, 1, 64, 64], (tch::Kind::Float, tch::Device::Cpu));
    // Outputs reversed, and the sidecar says so: the backend must map them back.
    let mut forward = |inputs: &[tch::Tensor]| vec![reference.forward(&inputs[0]).flip([1])];
    let module =
        tch::CModule::create_by_tracing("FerMiniXception", "forward", &[example], &mut forward).expect("trace");
    module.save(&path).expect("save");
    let sidecar = serde_json::json!({
        "format_version": 1, "model_id": "fer-traced", "input_width": 64, "input_height": 64, "channels": 1,
        "normalisation": "minus_one_to_one", "class_order": ["neutral", "surprise", "sad", "happy", "fear", "disgust", "angry"],
        "output": "probabilities"
    });
    std::fs::write(dir.path().join("fer.json"), sidecar.to_string()).expect("sidecar");
    let mut scripted = TorchScriptModel::load(&path, None, tch::Device::Cpu).expect("load");
    let image = read_image(&fixture("faces/astronaut.png")).expect("read");
    let mut haar = HaarDetector::open(Path::new(DEFAULT_HAAR_CASCADE)).expect("cascade");
    let face = haar.detect(&image).expect("detect")[0];
    let crop = PaddedFrame::new(&image, false).expect("pad").crop(face, scripted.input()).expect("crop");
    let mut builtin = model();
    let a = builtin.predict(std::slice::from_ref(&crop)).expect("builtin")[0];
    let b = scripted.predict(&[crop]).expect("scripted")[0];
    let worst = a.0.iter().zip(b.0).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
    assert!(worst < 1e-6, "{a:?} vs {b:?}");
    let err = TorchScriptModel::load(&dir.path().join("missing.pt"), None, tch::Device::Cpu).expect_err("no sidecar");
    assert!(err.to_string().contains("missing.json"), "{err}");
}

#[test]
fn an_onnx_export_run_by_opencv_dnn_agrees_with_the_tch_model() {
    use blendlab_perception::emotion::external::OnnxModel;
    let python = repo().join(".venv/bin/python");
    let dir = tempfile::tempdir().expect("tempdir");
    let onnx = dir.path().join("fer.onnx");
    let out = Command::new(&python)
        .arg(repo().join("scripts/dev/fer_to_onnx.py"))
        .arg(fixture("models/fer_emotion_model.hdf5"))
        .arg(&onnx)
        .output()
        .expect("python runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let sidecar = serde_json::json!({
        "format_version": 1, "model_id": "fer-onnx", "input_width": 64, "input_height": 64, "channels": 1,
        "normalisation": "minus_one_to_one",
        "class_order": ["angry", "disgust", "fear", "happy", "sad", "surprise", "neutral"], "output": "probabilities"
    });
    std::fs::write(dir.path().join("fer.json"), sidecar.to_string()).expect("sidecar");
    let mut dnn = OnnxModel::load(&onnx, None).expect("OpenCV reads the ONNX");
    let mut builtin = model();
    let mut haar = HaarDetector::open(Path::new(DEFAULT_HAAR_CASCADE)).expect("cascade");
    let mut crops = Vec::new();
    for name in ["faces/astronaut.png", "faces/grace_hopper_512x512.jpg"] {
        let image = read_image(&fixture(name)).expect("read");
        let face = haar.detect(&image).expect("detect")[0];
        crops.push(PaddedFrame::new(&image, false).expect("pad").crop(face, builtin.input()).expect("crop"));
    }
    let a = builtin.predict(&crops).expect("tch");
    let b = dnn.predict(&crops).expect("dnn");
    let worst = a.iter().zip(&b).flat_map(|(x, y)| x.0.iter().zip(y.0).map(|(p, q)| (p - q).abs())).fold(0.0, f32::max);
    assert!(worst <= 1e-4, "max |tch - OpenCV DNN| = {worst}");
    eprintln!("max |tch - OpenCV DNN| over {} real face crops: {worst:.2e}", crops.len());
}

#[test]
fn the_face_images_subject_drives_the_real_model_end_to_end() {
    use blendlab_perception::replay::FaceImagesSubject;
    use blendlab_perception::synthetic_face::LatentState;
    let mapping =
        FaceImagesSubject::fixture_mapping(&fixture("faces/astronaut.png"), &fixture("faces/grace_hopper_512x512.jpg"));
    let mut subject = FaceImagesSubject::new(perceiver(), mapping).expect("subject");
    let calm = subject.sample(LatentState::InControl).expect("sample").probs.expect("a face");
    let lost = subject.sample(LatentState::LostInFog).expect("sample").probs.expect("a face");
    assert!(calm.get("happy").unwrap_or(0.0) > 0.9, "{calm:?}");
    assert!(lost.get("neutral").unwrap_or(0.0) > 0.9, "{lost:?}");
}

#[test]
fn the_ssd_detector_finds_the_same_faces_and_drives_the_pipeline() {
    use blendlab_perception::ssd::SsdDetector;
    use blendlab_perception::tracker::FaceDetector;
    let mut ssd = SsdDetector::open_dir(&repo().join(".fixtures/models")).expect("ssd files from setup");
    let mut haar = HaarDetector::open(Path::new(DEFAULT_HAAR_CASCADE)).expect("cascade");
    for name in ["faces/astronaut.png", "faces/grace_hopper_512x512.jpg"] {
        let image = read_image(&fixture(name)).expect("read");
        let found = ssd.detect_scored(&image, 30).expect("detect");
        let reference = haar.detect(&image).expect("haar")[0];
        assert!(!found.is_empty(), "{name}: no face");
        assert!(found[0].0.iou(&reference) > 0.3, "{name}: {:?} vs Haar {reference:?}", found[0]);
        assert!(found.iter().all(|(f, s)| f.x >= 0 && f.y >= 0 && f.x + f.width <= image.cols() && *s >= 0.5));
    }
    let tracker = FaceTracker::with_detector(Box::new(ssd), TrackerSettings::per_image());
    let mut p = Perceiver::new(tracker, Box::new(model()));
    let sample = p.process(&frame(read_image(&fixture("faces/astronaut.png")).expect("read"))).expect("process");
    assert!(sample.probs.is_some_and(|pr| pr.get("happy").unwrap_or(0.0) > 0.5), "{sample:?}");
    let err = SsdDetector::open_dir(Path::new("/nonexistent")).expect_err("missing");
    assert!(err.to_string().contains("/nonexistent/res10_deploy.prototxt"), "{err}");
}
