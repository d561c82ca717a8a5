//! Wall-clock time as the wire protocol states it: seconds since the Unix epoch.

/// Now, in seconds since the Unix epoch (0 on a clock set before it).
pub fn unix_now_s() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}
