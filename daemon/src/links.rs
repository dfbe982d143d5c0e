//! Links that zenoh refused at the handshake: under mutual TLS over QUIC, a peer without a
//! client certificate or with one of another CA. zenoh tells the application nothing of them;
//! it logs one event per refused connection. [`RefusedLinks`], a `tracing` layer installed with
//! the daemon's logging, counts that event whatever the log filter says, and the metrics export
//! the count as `swarmreid_links_refused_total{link}`.
//!
//! The event is zenoh 1.10's own (`zenoh_link_commons::quic::unicast`, error level, "Cannot
//! accept QUIC connection"): a zenoh upgrade that rewords it stops the count, and
//! `tests/security.rs` (a stranger refused, the count up) fails then.

use prometheus_client::metrics::counter::Counter;
use std::sync::LazyLock;
use tracing::Subscriber;
use tracing::field::{Field, Visit};
use tracing_subscriber::layer::{Context, Layer};

/// QUIC (and so TLS-over-QUIC) links refused, since start.
pub static QUIC_REFUSED: LazyLock<Counter> = LazyLock::new(Counter::default);

const TARGET: &str = "zenoh_link_commons::quic";
const MESSAGE: &str = "Cannot accept QUIC connection";

/// The counting layer; install it with [`filter`], so that it sees zenoh's QUIC acceptor's
/// errors only and every other event costs it nothing.
#[derive(Debug, Default)]
pub struct RefusedLinks;

/// What the layer is shown: errors of zenoh's QUIC acceptor (a static filter, whatever the
/// log's own filter).
pub fn filter() -> tracing_subscriber::filter::Targets {
    tracing_subscriber::filter::Targets::new().with_target(TARGET, tracing::Level::ERROR)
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
    *meta.level() == tracing::Level::ERROR && meta.target().starts_with(TARGET)
}

/// Whether an event's message is the refusal.
struct Message(bool);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}").starts_with(MESSAGE);
        }
    }
}
