//! Links that zenoh refused at the handshake: under mutual TLS over QUIC, a peer without a
//! client certificate or with one of another CA. zenoh tells the application nothing of them;
//! it logs one event per refused connection. [`RefusedLinks`], a `tracing` layer installed with
//! the daemon's logging, counts that event whatever the log filter says, and the metrics export
//! the count as `swarmreid_links_refused_total{link}`.
//!
//! The events are zenoh 1.10's own (`zenoh_link_commons::quic::unicast`): "QUIC acceptor failed"
//! (warning: the handshake failed, e.g. "peer sent no certificates") and "Cannot accept QUIC
//! connection" (error: the link after it). A zenoh upgrade that rewords them stops the count,
//! and `tests/security.rs` (a stranger refused, the count up) fails then.

use prometheus_client::metrics::counter::Counter;
use std::sync::LazyLock;
use tracing::Subscriber;
use tracing::field::{Field, Visit};
use tracing_subscriber::layer::{Context, Layer};

/// QUIC (and so TLS-over-QUIC) links refused, since start.
pub static QUIC_REFUSED: LazyLock<Counter> = LazyLock::new(Counter::default);

const TARGET: &str = "zenoh_link_commons::quic";
const MESSAGES: [&str; 2] = ["QUIC acceptor failed", "Cannot accept QUIC connection"];

/// The counting layer; install it with [`filter`], so that it sees zenoh's QUIC link's
/// warnings and errors only and every other event costs it nothing.
#[derive(Debug, Default)]
pub struct RefusedLinks;

/// What the layer is shown: warnings and errors of zenoh's QUIC link (a static filter, whatever
/// the log's own filter).
pub fn filter() -> tracing_subscriber::filter::Targets {
    tracing_subscriber::filter::Targets::new().with_target(TARGET, tracing::Level::WARN)
}

impl<S: Subscriber> Layer<S> for RefusedLinks {
    fn on_event(&self, event: &tracing::Event<'_>, _: Context<'_, S>) {
        if !is_acceptor_error(event.metadata()) {
            return;
        }
        let mut m = Message(false);
        event.record(&mut m);
        if m.0 {
            QUIC_REFUSED.inc();
        }
    }
}

fn is_acceptor_error(meta: &tracing::Metadata<'_>) -> bool {
    *meta.level() <= tracing::Level::WARN && meta.target().starts_with(TARGET)
}

/// Whether an event's message is the refusal.
struct Message(bool);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let text = format!("{value:?}");
            self.0 = MESSAGES.iter().any(|m| text.starts_with(m));
        }
    }
}
