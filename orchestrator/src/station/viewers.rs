//! The streams a station publishes for whoever watches (emotion samples, decisions, the game's
//! state): each a declared publisher that knows whether anything subscribes to it. A station
//! that nobody watches (a study run in one process without `--viz`) neither serialises nor puts
//! them; a viewer, a recorder or the orchestrator that subscribes, here or across a router, is
//! seen by the publisher's matching listener and gets every message from then on.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use zenoh::Wait as _;
use zenoh::qos::CongestionControl;

use blendlab_core::wire::keyspace::Stream;

use crate::net;

pub struct ViewerPublisher {
    publisher: zenoh::pubsub::Publisher<'static>,
    watched: Arc<AtomicBool>,
}

impl std::fmt::Debug for ViewerPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ViewerPublisher").field("watched", &self.watched()).finish_non_exhaustive()
    }
}

impl ViewerPublisher {
    /// A publisher on `key` for `stream`; `reliable` blocks under congestion, otherwise a slow
    /// viewer's messages are dropped.
    pub fn declare(session: &zenoh::Session, key: String, stream: Stream, reliable: bool) -> Result<Self, String> {
        let congestion = if reliable { CongestionControl::Block } else { CongestionControl::Drop };
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(congestion)
            .priority(net::priority(stream))
            .wait()
            .map_err(|e| format!("publisher on {key}: {e}"))?;
        let now = publisher.matching_status().wait().map_err(|e| format!("matching status of {key}: {e}"))?;
        let watched = Arc::new(AtomicBool::new(now.matching()));
        let flag = watched.clone();
        publisher
            .matching_listener()
            .callback(move |status| flag.store(status.matching(), Ordering::Relaxed))
            .background()
            .wait()
            .map_err(|e| format!("matching listener of {key}: {e}"))?;
        Ok(Self { publisher, watched })
    }

    /// Something subscribes to the stream now.
    pub fn watched(&self) -> bool {
        self.watched.load(Ordering::Relaxed)
    }

    pub fn put(&self, bytes: Vec<u8>) -> Result<(), String> {
        self.publisher.put(bytes).wait().map_err(|e| format!("put on {}: {e}", self.publisher.key_expr()))
    }
}
