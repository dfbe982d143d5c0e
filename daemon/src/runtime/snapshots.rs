//! The gallery snapshot: the reply to `swarm/<r>/snapshot` and the file a daemon persists
//! (streamed into a temporary file on the loop, made durable off it).

use super::Daemon;
use crate::metrics::ResultLabel;
use crate::persist;
use swarm_reid_proto::{self as wire, convert};

impl Daemon {
    /// The encoded snapshot, written straight from the gallery's storage (a full gallery is
    /// megabytes: no intermediate copy).
    fn snapshot_bytes(&self) -> Vec<u8> {
        let engine = self.node.engine();
        let views = engine.class_views();
        wire::encode_snapshot(&convert::engine_snapshot_ref(engine, &views, self.last_step(), self.last_now))
    }

    pub(super) fn reply_snapshot(&self, q: zenoh::query::Query) {
        let bytes = self.snapshot_bytes();
        let metrics = self.metrics.clone();
        self.tasks.spawn(async move {
            let n = bytes.len();
            match q.reply(q.key_expr().clone(), bytes).await {
                Ok(()) => metrics.message("out", "snapshot", "ok", n),
                Err(e) => {
                    metrics.message("out", "snapshot", "error", n);
                    tracing::warn!(error = %e, "snapshot reply failed");
                }
            }
        });
    }

    /// Stream the snapshot into a temporary file now; return the durable part (fsync, rename)
    /// to run off the loop. `None` without a snapshot directory (or when the write failed,
    /// which is counted and logged: the previous snapshot stays).
    pub(super) fn write_snapshot(&mut self) -> Option<impl FnOnce() + Send + 'static> {
        let dir = self.cfg.snapshot_dir.clone()?;
        let path = persist::path_of(&dir, self.me);
        let engine = self.node.engine();
        let views = engine.class_views();
        let snap = convert::engine_snapshot_ref(engine, &views, self.last_step(), self.last_now);
        let metrics = self.metrics.clone();
        self.dirty = false;
        let failed = |e: persist::PersistError| {
            metrics.snapshot_writes.get_or_create(&ResultLabel { result: "error" }).inc();
            tracing::error!(error = %e, "snapshot not written; the previous one stays");
        };
        let pending = match persist::begin(&path, |w| wire::encode_snapshot_to(&snap, w)) {
            Ok(p) => p,
            Err(e) => {
                failed(e);
                return None;
            }
        };
        let metrics = self.metrics.clone();
        Some(move || match pending.commit() {
            Ok(()) => {
                metrics.snapshot_writes.get_or_create(&ResultLabel { result: "ok" }).inc();
            }
            Err(e) => {
                metrics.snapshot_writes.get_or_create(&ResultLabel { result: "error" }).inc();
                tracing::error!(error = %e, "snapshot not committed; the previous one stays");
            }
        })
    }
}
