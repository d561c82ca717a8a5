//! Zenoh self-check: a router on 127.0.0.1 and a client exchange a JSON message through a
//! subscriber, and a get through a queryable, the two patterns the study loop is built on.

use std::time::{Duration, Instant};

use crate::net::{self, NetError, zenoh_err};
use blendlab_core::wire::protocol::{self, SelfcheckEcho, SelfcheckPing};
use serde::Serialize;

const WAIT: Duration = Duration::from_secs(10);

#[derive(Debug, Clone, Serialize)]
pub struct ZenohExchange {
    pub zenoh_version: String,
    pub endpoint: String,
    pub router_zid: String,
    pub client_zid: String,
    pub received: SelfcheckPing,
    /// Whether the delivered sample carried a Zenoh (HLC) timestamp.
    pub received_timestamped: bool,
    pub echo: SelfcheckEcho,
    pub put_to_delivery_ms: f64,
    pub get_round_trip_ms: f64,
}

async fn within<T>(what: &str, fut: impl std::future::Future<Output = T>) -> Result<T, NetError> {
    tokio::time::timeout(WAIT, fut).await.map_err(|_| NetError::Timeout { what: what.into(), waited: WAIT })
}

/// Runs the exchange on a fresh router bound to a free port on 127.0.0.1.
pub async fn router_client_exchange(run_id: &str) -> Result<ZenohExchange, NetError> {
    let endpoint = net::tcp_endpoint(net::free_local_port()?);
    let router = zenoh::open(net::router_config(std::slice::from_ref(&endpoint))?)
        .await
        .map_err(zenoh_err(format!("opening a router on {endpoint}")))?;
    let result = exchange_through(&router, &endpoint, run_id).await;
    router.close().await.map_err(zenoh_err("closing the router"))?;
    result
}

async fn exchange_through(router: &zenoh::Session, endpoint: &str, run_id: &str) -> Result<ZenohExchange, NetError> {
    let message_key = protocol::selfcheck::message_key(run_id);
    let echo_key = protocol::selfcheck::echo_key(run_id);
    let router_zid = router.zid().to_string();

    let subscriber =
        router.declare_subscriber(&message_key).await.map_err(zenoh_err(format!("subscribing to {message_key}")))?;
    let queryable =
        router.declare_queryable(&echo_key).await.map_err(zenoh_err(format!("declaring a queryable on {echo_key}")))?;
    let served_by = router_zid.clone();
    let echo_task = tokio::spawn(async move {
        while let Ok(query) = queryable.recv_async().await {
            let reply = match query.payload().map(|p| serde_json::from_slice::<SelfcheckPing>(&p.to_bytes())) {
                Some(Ok(ping)) => {
                    SelfcheckEcho { protocol_version: protocol::PROTOCOL_VERSION, ping, served_by: served_by.clone() }
                }
                _ => {
                    let _ = query.reply_err("expected a SelfcheckPing as JSON payload").await;
                    continue;
                }
            };
            let body = serde_json::to_vec(&reply).unwrap_or_default();
            let _ = query.reply(query.key_expr().clone(), body).await;
        }
    });

    let client = zenoh::open(net::client_config(&[endpoint.to_string()], Duration::from_secs(5))?)
        .await
        .map_err(zenoh_err(format!("opening a client of {endpoint}")))?;
    let client_zid = client.zid().to_string();

    let ping = |seq: u64, text: &str| SelfcheckPing {
        protocol_version: protocol::PROTOCOL_VERSION,
        run_id: run_id.to_string(),
        seq,
        text: text.to_string(),
    };
    let sent = ping(1, "put through the router");
    let started = Instant::now();
    client
        .put(&message_key, serde_json::to_vec(&sent).unwrap_or_default())
        .await
        .map_err(zenoh_err(format!("put on {message_key}")))?;
    let sample = within("the message on the router's subscriber", subscriber.recv_async())
        .await?
        .map_err(|e| NetError::Zenoh { context: "receiving".into(), message: e.to_string() })?;
    let put_to_delivery_ms = started.elapsed().as_secs_f64() * 1e3;
    let received: SelfcheckPing = serde_json::from_slice(&sample.payload().to_bytes())
        .map_err(|e| NetError::BadMessage { key: message_key.clone(), message: e.to_string() })?;

    let asked = ping(2, "get answered by the router's queryable");
    let started = Instant::now();
    let replies = client
        .get(&echo_key)
        .payload(serde_json::to_vec(&asked).unwrap_or_default())
        .timeout(WAIT)
        .await
        .map_err(zenoh_err(format!("get on {echo_key}")))?;
    let reply = within("the queryable's reply", replies.recv_async())
        .await?
        .map_err(|e| NetError::Zenoh { context: "receiving a reply".into(), message: e.to_string() })?;
    let get_round_trip_ms = started.elapsed().as_secs_f64() * 1e3;
    let reply_sample = reply.result().map_err(|e| NetError::Zenoh {
        context: format!("reply on {echo_key}"),
        message: format!("{:?}", e.payload()),
    })?;
    let echo: SelfcheckEcho = serde_json::from_slice(&reply_sample.payload().to_bytes())
        .map_err(|e| NetError::BadMessage { key: echo_key.clone(), message: e.to_string() })?;

    client.close().await.map_err(zenoh_err("closing the client"))?;
    echo_task.abort();
    Ok(ZenohExchange {
        zenoh_version: zenoh::GIT_VERSION.to_string(),
        endpoint: endpoint.to_string(),
        router_zid,
        client_zid,
        received,
        received_timestamped: sample.timestamp().is_some(),
        echo,
        put_to_delivery_ms,
        get_round_trip_ms,
    })
}

/// Whether a router answers at `endpoint`: opens a client session and asks for its routers.
pub async fn router_reachable(endpoint: &str, timeout: Duration) -> Result<String, NetError> {
    let session = zenoh::open(net::client_config(&[endpoint.to_string()], timeout)?)
        .await
        .map_err(zenoh_err(format!("no router answered at {endpoint}")))?;
    let router = session.info().routers_zid().await.next().map(|z| z.to_string());
    let _ = session.close().await;
    router.ok_or_else(|| NetError::Zenoh { context: endpoint.into(), message: "connected, but to no router".into() })
}
