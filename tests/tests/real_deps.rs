//! Each real dependency, exercised so that a stand-in could not pass.

use std::collections::HashSet;
use std::time::Duration;

use blendlab_orchestrator::net;
use blendlab_orchestrator::selfcheck::{metrics, rerun as rerun_check, zenoh as zenoh_check};
use blendlab_tests::fixture;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_router_and_client_exchange_json_and_answer_a_get() {
    let x = zenoh_check::router_client_exchange("test-exchange").await.expect("exchange");
    assert!(x.endpoint.starts_with("tcp/127.0.0.1:"), "{}", x.endpoint);
    assert_eq!(x.received.run_id, "test-exchange");
    assert_eq!(x.received.seq, 1);
    assert_eq!(x.echo.ping.seq, 2, "the reply must carry the get's own payload");
    assert_eq!(x.echo.served_by, x.router_zid);
    assert_ne!(x.router_zid, x.client_zid, "two distinct sessions");
    assert!(x.received_timestamped, "timestamping is enabled on every session");
    assert!(x.zenoh_version.starts_with("v1.10."), "{}", x.zenoh_version);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_client_finds_a_live_router_and_not_a_closed_port() {
    let endpoint = net::tcp_endpoint(net::free_local_port().expect("port"));
    let err =
        zenoh_check::router_reachable(&endpoint, Duration::from_millis(500)).await.expect_err("nothing listens there");
    assert!(err.to_string().contains(&endpoint), "the error names the endpoint: {err}");

    let router =
        zenoh::open(net::router_config(std::slice::from_ref(&endpoint)).expect("config")).await.expect("router");
    let zid = zenoh_check::router_reachable(&endpoint, Duration::from_secs(5)).await.expect("router answers");
    assert_eq!(zid, router.zid().to_string());
    router.close().await.expect("close");
}

#[test]
fn rerun_recording_is_saved_and_decodes_back() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("check.rrd");
    let r = rerun_check::save_and_read_back(&path, 37).expect("record");
    assert_eq!(r.rows_by_entity.get("/selfcheck/scalar"), Some(&37), "{:?}", r.rows_by_entity);
    assert_eq!(r.rows_by_entity.get("/selfcheck/image"), Some(&1));
    assert_eq!(r.rows_by_entity.get("/selfcheck/points"), Some(&1));
    assert_eq!(r.rows_by_entity.get("/selfcheck/log"), Some(&1));
    assert!(r.bytes > 32 * 16 * 3, "the image alone is larger than {} bytes", r.bytes);
}

#[test]
fn rerun_decoder_rejects_a_file_that_is_not_a_recording() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("not.rrd");
    std::fs::write(&path, b"this is not an rrd file at all").expect("write");
    let err = rerun_check::rows_by_entity(&path).expect_err("must not decode");
    assert!(err.to_string().contains("not.rrd"), "names the file: {err}");
}

#[test]
fn opencv_haar_finds_the_one_face_in_a_photograph_and_none_in_a_blank() {
    use opencv::core::{CV_8UC3, Mat, Scalar};
    let mut detector =
        blendlab_perception::HaarDetector::open(std::path::Path::new(blendlab_perception::DEFAULT_HAAR_CASCADE))
            .expect("Debian's opencv-data cascade");
    let faces = detector.detect_in_file(&fixture("faces/grace_hopper_512x512.jpg")).expect("detect");
    assert_eq!(faces.len(), 1, "{faces:?}");
    let face = faces[0];
    assert!((100..=400).contains(&face.width) && face.x >= 0 && face.x + face.width <= 512, "{face:?}");
    let blank = Mat::new_rows_cols_with_default(480, 640, CV_8UC3, Scalar::all(128.0)).expect("mat");
    assert!(detector.detect(&blank).expect("detect").is_empty());
}

#[test]
fn opencv_rejects_a_file_that_is_not_a_cascade_naming_it() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("fake-cascade.xml");
    std::fs::write(&path, "<opencv_storage></opencv_storage>").expect("write");
    let err = blendlab_perception::HaarDetector::open(&path).expect_err("not a cascade");
    assert!(err.to_string().contains("fake-cascade.xml"), "{err}");
}

#[test]
fn libtorch_trains_saves_and_reloads_exactly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let run = blendlab_agents::selfcheck::train_and_reload(tch::Device::Cpu, 200, 3, dir.path()).expect("train");
    assert!(run.loss_last < run.loss_first / 20.0, "{run:?}");
    assert_eq!(run.reload_max_abs_diff, 0.0);
    assert_eq!(run.parameters, 2 * 16 + 16 + 16 + 1);
    // Same seed, same result, bit for bit.
    let again = blendlab_agents::selfcheck::train_and_reload(tch::Device::Cpu, 200, 3, dir.path()).expect("train");
    assert_eq!(run.loss_last.to_bits(), again.loss_last.to_bits());
}

#[test]
fn libtorch_refuses_a_checkpoint_of_other_dimensions() {
    use tch::nn;
    let dir = tempfile::tempdir().expect("tempdir");
    blendlab_agents::selfcheck::train_and_reload(tch::Device::Cpu, 1, 1, dir.path()).expect("train");
    let mut vs = nn::VarStore::new(tch::Device::Cpu);
    // Initialisation draws from libtorch's global generator: under the lock, or it would
    // interleave with the seeded run of the test beside this one.
    let _wider = blendlab_agents::determinism::with_torch_seed(0, || {
        nn::linear(vs.root() / "hidden", 2, 32, Default::default())
    });
    let err = vs.load(dir.path().join("selfcheck.safetensors")).expect_err("16 hidden units saved, 32 asked");
    assert!(err.to_string().to_lowercase().contains("shape") || err.to_string().contains("hidden"), "{err}");
}

#[test]
fn prometheus_exposition_carries_the_values_observed() {
    let x = metrics::encode_and_parse().expect("encode");
    assert_eq!(x.samples["blendlab_selfcheck_steps_total"], 1000.0);
    assert_eq!(x.samples["blendlab_selfcheck_stations"], 3.0);
    assert_eq!(x.samples["blendlab_selfcheck_latency_seconds_count"], 4.0);
    assert_eq!(x.samples["blendlab_selfcheck_latency_seconds_bucket{le=\"0.001\"}"], 1.0);
    assert_eq!(x.samples["blendlab_selfcheck_latency_seconds_bucket{le=\"+Inf\"}"], 4.0);
    assert!(x.content_type.starts_with("text/plain"), "{}", x.content_type);
}

#[test]
fn physics_is_deterministic_across_drop_heights() {
    let heights = [1.0_f32, 2.5, 5.0];
    let fingerprints: HashSet<Vec<u32>> =
        heights.iter().map(|&h| blendlab_env::selfcheck::free_fall(h, 10.0, 0.02, 0.2).trajectory_bits).collect();
    assert_eq!(fingerprints.len(), heights.len(), "different drops, different trajectories");
    for h in heights {
        let run = blendlab_env::selfcheck::free_fall(h, 10.0, 0.02, 0.2);
        assert!(run.fall_time_error() < 0.1, "{h} m: {}", run.fall_time_error());
    }
}
