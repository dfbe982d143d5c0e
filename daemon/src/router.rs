//! `swarm-reid-daemon router`: a zenoh router and nothing else, the rendezvous of a swarm whose
//! daemons connect to it (the compose and Kubernetes swarms). It takes the daemon's `[zenoh]`
//! settings (endpoints, zenoh's own file for TLS or access control), so a swarm needs one image
//! and one zenoh version, not a separate `zenohd`. Robots still talk to each other directly:
//! with gossip on they learn of each other through the router and dial (the greater id only).

use crate::config::ZenohSettings;
use tokio_util::sync::CancellationToken;

/// What the router prints on stdout once it listens: one JSON line, like the daemon's ready line.
#[derive(Debug, serde::Serialize)]
struct RouterReady<'a> {
    router: &'a str,
    listen: Vec<String>,
}

/// Route until `shutdown`.
pub async fn run(cfg: &ZenohSettings, shutdown: CancellationToken) -> anyhow::Result<()> {
    let session = crate::runtime::open_zenoh(cfg, Some("router")).await?;
    let zid = session.zid().to_string();
    let listen = cfg.listen.clone().unwrap_or_default();
    println!("{}", serde_json::to_string(&RouterReady { router: &zid, listen: listen.clone() })?);
    tracing::info!(zid, ?listen, "router ready");
    shutdown.cancelled().await;
    tracing::info!("router shutting down");
    session.close().await.map_err(|e| anyhow::anyhow!("zenoh close: {e}"))
}
