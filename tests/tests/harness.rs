//! The test runner's own check: a test that hangs must fail by name within its time limit
//! (`.config/nextest.toml`), not hold CI until its 90-minute limit.
//!
//!     BLENDLAB_TEST_HANG=1 .fixtures/tools/cargo-nextest nextest run -p blendlab-tests --test harness
//!
//! fails within 10 s, naming `a_hung_test_is_killed_by_its_time_limit_and_named` as TIMEOUT.

#[test]
fn a_hung_test_is_killed_by_its_time_limit_and_named() {
    if std::env::var_os("BLENDLAB_TEST_HANG").is_none() {
        return;
    }
    loop {
        std::thread::sleep(std::time::Duration::from_secs(3600));
    }
}
