//! MQTT publishing (DESIGN.md §6): the only module that knows topics and talks to a broker.
//!
//! Owns:
//! - [`topics`]: every topic name under the prefix `wheat3dgs/<rig_id>` and the rules for the
//!   ids that appear in topics;
//! - [`broker`]: the broker URL of the config (`mqtt://host[:port]`, `mqtts://` with the
//!   `mqtt-tls` cargo feature);
//! - [`payload`]: the JSON payloads — `wheat3dgs.plot-summary/1` ([`PlotSummary`], built from
//!   the phenotype row summaries and ANOVA), `state`, `stats` and `events`;
//! - [`command`]: the `cmd/scan` payload schema and its validation;
//! - [`outbox`]: the persistent store-and-forward queue of summaries (SQLite, WAL);
//! - [`homeassistant`]: the Home Assistant discovery documents (sensors reading the topics above);
//! - [`client`]: the [`Publisher`] task on `rumqttc`: last will, `status`, reconnect with
//!   backoff, outbox drain and PUBACK tracking, `cmd/scan` subscription.
//!
//! Delivery guarantees: summaries are at-least-once (stored before they are published, removed
//! on PUBACK; consumers de-duplicate on `msg_id`); `state` is latest-wins (re-published on every
//! connect); `events` and `stats` are best-effort (dropped while the broker is unreachable).
//!
//! TLS: `mqtts://` URLs need the cargo feature `mqtt-tls` (rustls with the system's root
//! certificates); it is off by default because it compiles a crypto provider from C.

pub mod broker;
pub mod client;
pub mod command;
pub mod error;
pub mod homeassistant;
pub mod outbox;
pub mod payload;
pub mod topics;

pub use broker::BrokerUrl;
pub use client::{Credentials, EventSender, Link, Publisher, PublisherOptions};
pub use command::ScanCommand;
pub use error::{PublishError, Result};
pub use homeassistant::{Discovery, DiscoveryPlot};
pub use outbox::{Outbox, OutboxEntry, MAX_PAYLOAD_BYTES};
pub use payload::{
    EventPayload, LastScan, Phase, PlotSummary, Quality, RowTraits, ScanOutcome, Severity, StatePayload,
    StatsPayload, SummaryInput, TraitStats, SUMMARY_SCHEMA,
};
pub use topics::{Status, Topics};
