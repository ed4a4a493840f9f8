//! The MQTT client task ([`Publisher`]) on `rumqttc`: connection life cycle, the outbox drain,
//! PUBACK tracking and the `cmd/scan` subscription.
//!
//! Connection: MQTT 3.1.1, clean session, last will `status` = `offline` (retained, QoS 1).
//! A `cmd/scan` payload over `max_command_bytes` is rejected with an event; every packet up to
//! MQTT's own maximum (256 MiB) is read so that no message costs the connection (3.1.1 has no
//! way to ask the broker for a smaller limit). The price is memory: rumqttc's read buffer grows
//! to the largest packet received, so where publishers are not trusted set the broker's
//! `message_size_limit` (Mosquitto) or an ACL on `cmd/scan` to bound it.
//! After every CONNACK the task publishes `status` = `online` (retained), subscribes to
//! `cmd/scan` (QoS 1), re-publishes the latest `state` (retained) and sends the outbox, oldest
//! first, at most `window` summaries in flight. With Home Assistant discovery configured
//! ([`PublisherOptions::discovery`]) it also subscribes to `<discovery_prefix>/status` and
//! publishes every discovery document (retained), at most [`DISCOVERY_BATCH`] requests queued
//! at a time so summaries are never starved; Home Assistant's `online` there sends them again. When the connection fails it retries with
//! exponential backoff (`reconnect_min` doubling up to `reconnect_max`, reset on connect).
//! [`Publisher::shutdown`] publishes `status` = `stopped` (retained), waits for its PUBACK and
//! sends DISCONNECT, so the broker discards the will; dropping the [`Publisher`] (or a crash)
//! closes the socket without DISCONNECT and the broker publishes `offline`.
//!
//! PUBACK tracking: rumqttc numbers QoS 1 publishes itself and reports each as
//! `Outgoing::Publish(pkid)` in the order the requests were made. The task is the only one
//! that makes requests and it makes them only while connected, so a FIFO of what it sent maps
//! each packet id to its outbox row; the PUBACK with that id deletes the row. When the
//! connection drops, rumqttc discards unacknowledged publishes (clean session) and the task
//! forgets its map: every row still in the outbox is sent again after the next CONNACK.
//!
//! Recorded events ([`kinds::RECORDED`]: `scan_finished`, `scan_failed`, `camera_lost`,
//! `disk_low`) go through the outbox like summaries (not retained, each with a `msg_id`).
//! Best effort: other `events` and `stats` are sent only while connected and are dropped
//! otherwise (counted in [`Link::events_dropped`]); they are not retained and never stored.
//! `state` is latest-wins: only the newest value is kept and it is re-published on every connect.

use std::collections::{HashMap, HashSet, VecDeque};
use std::path::PathBuf;
use std::time::Duration;

use rumqttc::{
    AsyncClient, ConnectionError, Event, EventLoop, LastWill, MqttOptions, NetworkOptions, Outgoing, Packet,
    Publish, QoS, SubscribeReasonCode,
};
use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinHandle;
use tokio::time::{self, Instant, MissedTickBehavior};

use super::broker::BrokerUrl;
use super::command::{parse_scan_command, ScanCommand};
use super::error::{PublishError, Result};
use super::outbox::{Message, Outbox, MAX_PAYLOAD_BYTES};
use super::payload::{kinds, EventPayload, PlotSummary, Severity, StatePayload, StatsPayload};
use super::topics::{Status, Topics};
use crate::config::MqttConfig;
use crate::pipeline::season::PlotSeason;

/// Largest `mqtt.max_command_bytes`.
pub const MAX_COMMAND_BYTES_LIMIT: usize = 16 * 1024 * 1024;
/// Largest incoming MQTT packet: the protocol's own limit (a remaining length of at most
/// 268 435 455 bytes plus a 5-byte fixed header). MQTT 3.1.1 cannot tell the broker a limit,
/// and rumqttc drops the connection on a packet above its setting, so any lower setting would
/// let one large (or retained) message keep the daemon off the broker. Every packet a broker
/// can send is therefore read; a command above `mqtt.max_command_bytes` is then rejected with
/// an event. Memory follows the packets actually received (the buffer grows to the largest
/// one), not this bound.
const MAX_INCOMING_PACKET: usize = 268_435_455 + 5;
/// Discovery documents handed to rumqttc while fewer than this many requests wait in its queue.
pub const DISCOVERY_BATCH: usize = 16;
/// Largest outgoing MQTT packet: any outbox payload plus topic and header.
const MAX_OUTGOING_PACKET: usize = MAX_PAYLOAD_BYTES + 64 * 1024;

/// Everything the publisher needs; [`PublisherOptions::from_config`] gives the defaults.
#[derive(Clone, Debug)]
pub struct PublisherOptions {
    pub broker: BrokerUrl,
    /// MQTT client id (unique per broker: a second client with the same id takes over).
    pub client_id: String,
    /// MQTT keep-alive; zero disables it, otherwise whole seconds from 1 s to 65535 s.
    pub keep_alive: Duration,
    pub topics: Topics,
    /// The SQLite outbox file (created if missing).
    pub outbox_path: PathBuf,
    /// First reconnect delay (default 0.5 s); doubles after each failure.
    pub reconnect_min: Duration,
    /// Longest reconnect delay (default 30 s).
    pub reconnect_max: Duration,
    /// TCP connect + CONNACK timeout, whole seconds (default 5 s).
    pub connect_timeout: Duration,
    /// Period of `stats` (default 60 s).
    pub stats_interval: Duration,
    /// Summaries in flight at once (default 8).
    pub window: usize,
    /// How long [`Publisher::shutdown`] waits for the PUBACK of `stopped` (default 5 s).
    pub shutdown_timeout: Duration,
    /// Valid `cmd/scan` commands waiting for the daemon (default 8); more are dropped with an
    /// event.
    pub command_capacity: usize,
    /// Largest `cmd/scan` payload taken (default 64 KiB, `mqtt.max_command_bytes`); a larger
    /// one is rejected with a `command_rejected` event and costs nothing else.
    pub max_command_bytes: usize,
    /// Username and password for the broker; `None`: anonymous. Never from the config file
    /// (the daemon reads the password from a file or a systemd credential).
    pub credentials: Option<Credentials>,
    /// Home Assistant discovery documents; `None` (the default): none are published.
    pub discovery: Option<std::sync::Arc<super::Discovery>>,
    /// Speak for the rig (the default): the retained `status` (`online`, `stopped`, the last
    /// will `offline`) and the `cmd/scan` subscription. Off for a one-shot publisher beside
    /// the daemon (`wheatd reprocess`), which must not say the rig went offline.
    pub announce: bool,
}

/// Broker login. `Debug` never shows the password, so options and errors can be logged.
#[derive(Clone, PartialEq, Eq)]
pub struct Credentials {
    pub username: String,
    pub password: String,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials")
            .field("username", &self.username)
            .field("password", &"<redacted>")
            .finish()
    }
}

impl PublisherOptions {
    /// Options from the `[mqtt]` config section for rig `rig_id`, with the outbox at
    /// `outbox_path`.
    pub fn from_config(cfg: &MqttConfig, rig_id: &str, outbox_path: impl Into<PathBuf>) -> Result<Self> {
        let o = PublisherOptions {
            broker: BrokerUrl::parse(&cfg.url)?,
            client_id: cfg.client_id.clone(),
            keep_alive: Duration::from_secs(cfg.keepalive_s),
            topics: Topics::from_config(cfg, rig_id)?,
            outbox_path: outbox_path.into(),
            reconnect_min: Duration::from_millis(500),
            reconnect_max: Duration::from_secs(30),
            connect_timeout: Duration::from_secs(5),
            stats_interval: Duration::from_secs(60),
            window: 8,
            shutdown_timeout: Duration::from_secs(5),
            command_capacity: 8,
            max_command_bytes: cfg.max_command_bytes,
            credentials: None,
            discovery: None,
            announce: true,
        };
        o.validate()?;
        Ok(o)
    }

    /// Checks every option's range (the values rumqttc would otherwise panic on included).
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &'static str, reason: String| Err(PublishError::BadOption { key, reason });
        if self.client_id.is_empty() || self.client_id.starts_with(' ') || self.client_id.len() > 65535 {
            return bad(
                "client_id",
                format!("must be 1..65535 bytes and not start with a space, found {:?}", self.client_id),
            );
        }
        let ka = self.keep_alive;
        if !(ka.is_zero() || (ka.subsec_nanos() == 0 && (1..=65535).contains(&ka.as_secs()))) {
            return bad("keepalive_s", format!("must be 0 (off) or 1..65535 whole seconds, found {ka:?}"));
        }
        if self.reconnect_min.is_zero() || self.reconnect_max < self.reconnect_min {
            return bad(
                "reconnect",
                format!("need 0 < min <= max, found {:?} and {:?}", self.reconnect_min, self.reconnect_max),
            );
        }
        if self.connect_timeout.as_secs() == 0 {
            return bad("connect_timeout", format!("must be at least 1 s, found {:?}", self.connect_timeout));
        }
        if self.stats_interval.is_zero() {
            return bad("stats_interval", "must be positive".into());
        }
        if !(1..=64).contains(&self.window) {
            return bad("window", format!("must be 1..64, found {}", self.window));
        }
        if self.command_capacity == 0 {
            return bad("command_capacity", "must be positive".into());
        }
        if !(1..=MAX_COMMAND_BYTES_LIMIT).contains(&self.max_command_bytes) {
            return bad(
                "max_command_bytes",
                format!("must be 1..={MAX_COMMAND_BYTES_LIMIT}, found {}", self.max_command_bytes),
            );
        }
        Ok(())
    }
}

/// The connection as the daemon (and tests) can watch it.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Link {
    /// Connected to the broker (CONNACK received, no error since).
    pub connected: bool,
    /// The broker confirmed the `cmd/scan` subscription on this connection.
    pub subscribed: bool,
    /// Successful connections since start.
    pub connects: u64,
    /// Summaries in the outbox not yet acknowledged.
    pub outbox_len: usize,
    /// Summaries acknowledged by the broker (and deleted from the outbox) since start.
    pub delivered: u64,
    /// Events and stats not sent because the broker was unreachable.
    pub events_dropped: u64,
    /// `cmd/scan` messages handed to the daemon since start.
    pub commands_taken: u64,
    /// `cmd/scan` messages rejected (malformed, retained, too large), each with an event.
    pub commands_rejected: u64,
    /// Valid `cmd/scan` messages dropped because the daemon's queue was full, each with an event.
    pub commands_dropped: u64,
    /// The last connection or outbox error, one line.
    pub last_error: Option<String>,
}

enum Request {
    /// A summary and, stored in the same transaction, the plot's season and the recorded event
    /// that go with it.
    Summary(
        Box<PlotSummary>,
        Option<Box<PlotSeason>>,
        Option<Box<EventPayload>>,
        oneshot::Sender<Result<()>>,
    ),
    Event(EventPayload),
    /// A recorded event whose sender waits until it is on disk.
    Record(Box<EventPayload>, oneshot::Sender<Result<()>>),
    /// A plot's season alone (a night without a summary: failed or refused).
    Season(Box<PlotSeason>),
    Shutdown(oneshot::Sender<Result<()>>),
}

/// Handle of the MQTT client task. Dropping it without [`shutdown`](Self::shutdown) aborts
/// the task and drops the connection without DISCONNECT (the broker then publishes the last
/// will `offline`), exactly like a crash.
pub struct Publisher {
    requests: mpsc::Sender<Request>,
    state: watch::Sender<Option<StatePayload>>,
    stats: watch::Sender<Option<StatsPayload>>,
    link: watch::Receiver<Link>,
    topics: Topics,
    task: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Publisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Publisher").field("topics", &self.topics).field("link", &*self.link.borrow()).finish()
    }
}

/// Publishes events to the publisher's task; cheap to clone, usable from blocking threads.
#[derive(Clone, Debug)]
pub struct EventSender {
    requests: mpsc::Sender<Request>,
}

impl EventSender {
    /// See [`Publisher::publish_event`].
    pub fn publish_event(&self, event: EventPayload) -> Result<()> {
        match self.requests.try_send(Request::Event(event)) {
            Ok(()) => Ok(()),
            Err(mpsc::error::TrySendError::Full(Request::Event(event)))
                if kinds::is_recorded(&event.kind) =>
            {
                let tx = self.requests.clone();
                match tokio::runtime::Handle::try_current() {
                    Ok(rt) => {
                        rt.spawn(async move {
                            let _ = tx.send(Request::Event(event)).await;
                        });
                        Ok(())
                    }
                    // Outside a runtime (a blocking thread of the daemon's): wait here.
                    Err(_) => tx.blocking_send(Request::Event(event)).map_err(|_| PublishError::Stopped),
                }
            }
            Err(mpsc::error::TrySendError::Full(_)) => {
                tracing::warn!("MQTT request queue full: event dropped");
                Ok(())
            }
            Err(mpsc::error::TrySendError::Closed(_)) => Err(PublishError::Stopped),
        }
    }
}

impl Publisher {
    /// Opens the outbox and starts the client task on the current Tokio runtime. Returns the
    /// handle and the receiver of valid `cmd/scan` commands.
    ///
    /// Errors (before anything is spawned) on invalid options, an outbox that cannot be
    /// opened, or when called outside a Tokio runtime. Broker problems are not errors: the task
    /// keeps retrying and reports them in [`Link`].
    pub fn start(opts: PublisherOptions) -> Result<(Publisher, mpsc::Receiver<ScanCommand>)> {
        opts.validate()?;
        let runtime = tokio::runtime::Handle::try_current().map_err(|_| PublishError::NoRuntime)?;
        let outbox = Outbox::open(&opts.outbox_path)?;
        let topics = opts.topics.clone();

        let mut mo = MqttOptions::new(opts.client_id.clone(), opts.broker.host.clone(), opts.broker.port);
        mo.set_keep_alive(opts.keep_alive)
            .set_clean_session(true)
            .set_max_packet_size(MAX_INCOMING_PACKET, MAX_OUTGOING_PACKET);
        if opts.announce {
            mo.set_last_will(LastWill::new(
                topics.status(),
                Status::Offline.as_str(),
                QoS::AtLeastOnce,
                true,
            ));
        }
        if let Some(c) = &opts.credentials {
            mo.set_credentials(c.username.clone(), c.password.clone());
        }
        #[cfg(feature = "mqtt-tls")]
        if opts.broker.tls {
            mo.set_transport(rumqttc::Transport::tls_with_default_config());
        }
        let (client, mut eventloop) = AsyncClient::new(mo, opts.window + 64);
        let mut net = NetworkOptions::new();
        net.set_connection_timeout(opts.connect_timeout.as_secs());
        eventloop.set_network_options(net);

        let (req_tx, req_rx) = mpsc::channel(256);
        let (state_tx, state_rx) = watch::channel(None);
        let (stats_tx, stats_rx) = watch::channel(None);
        let (cmd_tx, cmd_rx) = mpsc::channel(opts.command_capacity);
        let outbox_len = outbox.len()?;
        let (link_tx, link_rx) = watch::channel(Link { outbox_len, ..Link::default() });

        let worker = Worker::new(opts, outbox, client, cmd_tx, link_tx, stats_rx);
        let task = runtime.spawn(worker.run(eventloop, req_rx, state_rx));
        let publisher = Publisher {
            requests: req_tx,
            state: state_tx,
            stats: stats_tx,
            link: link_rx,
            topics,
            task: Some(task),
        };
        Ok((publisher, cmd_rx))
    }

    /// Stores `summary` in the outbox and returns once it is on disk; the task then publishes
    /// it (retained, QoS 1) as soon as the broker is reachable, and again after every reconnect
    /// until the broker acknowledges it.
    pub async fn publish_summary(&self, summary: &PlotSummary) -> Result<()> {
        self.request(|tx| Request::Summary(Box::new(summary.clone()), None, None, tx)).await
    }

    /// [`publish_summary`](Self::publish_summary) with a recorded event (the scan's
    /// `scan_finished`) stored in the same outbox transaction: a crash leaves both waiting or
    /// neither, so the night's record cannot lose the event while keeping the summary.
    pub async fn publish_summary_with_event(&self, summary: &PlotSummary, event: EventPayload) -> Result<()> {
        self.request(|tx| Request::Summary(Box::new(summary.clone()), None, Some(Box::new(event)), tx)).await
    }

    /// [`publish_summary_with_event`](Self::publish_summary_with_event) with the plot's updated
    /// season (retained on `plot/<plot_id>/season`) in the same outbox transaction.
    pub async fn publish_night(
        &self,
        summary: &PlotSummary,
        season: &PlotSeason,
        event: EventPayload,
    ) -> Result<()> {
        self.request(|tx| {
            Request::Summary(
                Box::new(summary.clone()),
                Some(Box::new(season.clone())),
                Some(Box::new(event)),
                tx,
            )
        })
        .await
    }

    /// Stores a plot's season (retained on `plot/<plot_id>/season`) in the outbox, for a night
    /// that has no summary to go with it (failed, refused). Not waited for; when 256 requests
    /// are queued it is dropped with a warning (the next night's update carries it).
    pub fn publish_season(&self, season: &PlotSeason) -> Result<()> {
        match self.requests.try_send(Request::Season(Box::new(season.clone()))) {
            Ok(()) => Ok(()),
            Err(mpsc::error::TrySendError::Full(_)) => {
                tracing::warn!("MQTT request queue full: season of {} not updated", season.plot_id);
                Ok(())
            }
            Err(mpsc::error::TrySendError::Closed(_)) => Err(PublishError::Stopped),
        }
    }

    /// Stores a recorded event ([`kinds::RECORDED`]) in the outbox and returns once it is on
    /// disk, so that a caller can order it before a state change (an event of another kind is
    /// sent best effort, as by [`publish_event`](Self::publish_event)).
    pub async fn record_event(&self, event: EventPayload) -> Result<()> {
        if !kinds::is_recorded(&event.kind) {
            return self.publish_event(event);
        }
        self.request(|tx| Request::Record(Box::new(event), tx)).await
    }

    async fn request(&self, make: impl FnOnce(oneshot::Sender<Result<()>>) -> Request) -> Result<()> {
        let (tx, rx) = oneshot::channel();
        self.requests.send(make(tx)).await.map_err(|_| PublishError::Stopped)?;
        rx.await.map_err(|_| PublishError::Stopped)?
    }

    /// Sets the retained `state` (latest wins; re-published on every connect).
    pub fn publish_state(&self, state: StatePayload) -> Result<()> {
        state.validate()?;
        self.state.send(Some(state)).map_err(|_| PublishError::Stopped)
    }

    /// Publishes an event (not retained, best effort: dropped while the broker is unreachable
    /// or when 256 requests are already queued). An event of a recorded kind
    /// ([`kinds::RECORDED`]) is never dropped: it goes to the outbox, and when the queue is
    /// full a task waits for room (ordering among such events is then not kept).
    pub fn publish_event(&self, event: EventPayload) -> Result<()> {
        self.event_sender().publish_event(event)
    }

    /// A handle that publishes events from elsewhere (a processing thread), as
    /// [`publish_event`](Self::publish_event).
    pub fn event_sender(&self) -> EventSender {
        EventSender { requests: self.requests.clone() }
    }

    /// Sets the figures of the next periodic `stats` message (`outbox_len` is filled in by the
    /// publisher).
    pub fn set_stats(&self, stats: StatsPayload) -> Result<()> {
        self.stats.send(Some(stats)).map_err(|_| PublishError::Stopped)
    }

    /// The connection status, updated by the task.
    pub fn link(&self) -> watch::Receiver<Link> {
        self.link.clone()
    }

    /// The topics in use.
    pub fn topics(&self) -> &Topics {
        &self.topics
    }

    /// Clean shutdown: publishes `status` = `stopped` (retained), waits up to
    /// `shutdown_timeout` for its PUBACK, disconnects and ends the task. Summaries not yet
    /// acknowledged stay in the outbox for the next start. When not connected it just ends the
    /// task (the broker keeps `offline`). Errors with [`PublishError::NotAcknowledged`] when
    /// the broker does not confirm `stopped` in time; the task has ended either way.
    pub async fn shutdown(mut self) -> Result<()> {
        let (tx, rx) = oneshot::channel();
        let result = match self.requests.send(Request::Shutdown(tx)).await {
            Ok(()) => rx.await.unwrap_or(Err(PublishError::Stopped)),
            Err(_) => Err(PublishError::Stopped),
        };
        if let Some(task) = self.task.take() {
            // The task ends right after answering; a panic in it is reported as stopped.
            if task.await.is_err() {
                return Err(PublishError::Stopped);
            }
        }
        result
    }
}

impl Drop for Publisher {
    fn drop(&mut self) {
        if let Some(task) = self.task.take() {
            task.abort();
        }
    }
}

/// What a request handed to rumqttc was, to act on its PUBACK.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Tag {
    Row { id: i64, revision: i64 },
    Stopped,
    Other,
}

struct ShutdownState {
    reply: oneshot::Sender<Result<()>>,
    deadline: Instant,
}

struct Worker {
    opts: PublisherOptions,
    client: AsyncClient,
    outbox: Outbox,
    topics: Topics,
    commands: mpsc::Sender<ScanCommand>,
    link: watch::Sender<Link>,
    stats: watch::Receiver<Option<StatsPayload>>,
    latest_state: Option<StatePayload>,
    connected: bool,
    /// Consecutive failed connection attempts.
    failures: u32,
    /// Publishes handed to rumqttc, waiting for their `Outgoing::Publish(pkid)`.
    sent: VecDeque<Tag>,
    /// The publish rumqttc holds back on a packet-id collision (`Outgoing::AwaitAck`).
    collided: Option<Tag>,
    /// Packet id -> what it carries, until its PUBACK.
    inflight: HashMap<u16, Tag>,
    /// Outbox rows sent on this connection and not acknowledged yet.
    rows_in_flight: HashSet<i64>,
    shutdown: Option<ShutdownState>,
    finished: bool,
    /// Recorded events stored so far (numbers their `msg_id`s).
    events_recorded: u64,
    /// Index of the next discovery document to send on this connection (`len`: all sent).
    discovery_next: usize,
}

impl Worker {
    fn new(
        opts: PublisherOptions,
        outbox: Outbox,
        client: AsyncClient,
        commands: mpsc::Sender<ScanCommand>,
        link: watch::Sender<Link>,
        stats: watch::Receiver<Option<StatsPayload>>,
    ) -> Worker {
        Worker {
            client,
            outbox,
            topics: opts.topics.clone(),
            commands,
            link,
            stats,
            latest_state: None,
            connected: false,
            failures: 0,
            sent: VecDeque::new(),
            collided: None,
            inflight: HashMap::new(),
            rows_in_flight: HashSet::new(),
            shutdown: None,
            finished: false,
            events_recorded: 0,
            discovery_next: usize::MAX,
            opts,
        }
    }

    async fn run(
        mut self,
        mut eventloop: EventLoop,
        mut requests: mpsc::Receiver<Request>,
        mut state_rx: watch::Receiver<Option<StatePayload>>,
    ) {
        let mut backoff = self.opts.reconnect_min;
        let period = self.opts.stats_interval;
        let mut stats_tick = time::interval_at(Instant::now() + period, period);
        stats_tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        loop {
            // Poll without ever cancelling the poll future (rumqttc's poll is not cancel
            // safe while it writes), serving the daemon's requests meanwhile.
            let polled = {
                let poll = eventloop.poll();
                tokio::pin!(poll);
                loop {
                    let deadline = self.shutdown.as_ref().map(|s| s.deadline);
                    tokio::select! {
                        r = &mut poll => break Some(r),
                        req = requests.recv() => match req {
                            Some(req) => self.on_request(req),
                            None => break None,
                        },
                        Ok(()) = state_rx.changed() => {
                            self.latest_state = state_rx.borrow_and_update().clone();
                            self.send_state();
                        }
                        _ = stats_tick.tick() => self.on_stats_tick(),
                        _ = time::sleep_until(deadline.unwrap_or_else(Instant::now)), if deadline.is_some() => {
                            self.finish_shutdown(false);
                        }
                    }
                    if self.finished {
                        break None;
                    }
                }
            };
            let Some(result) = polled else { return };
            match result {
                Ok(event) => {
                    let connack = matches!(event, Event::Incoming(Packet::ConnAck(_)));
                    self.on_event(event);
                    if connack {
                        backoff = self.opts.reconnect_min;
                    }
                }
                Err(e) => {
                    self.on_connection_error(&mut eventloop, e);
                    if self.finished {
                        return;
                    }
                    let until = Instant::now() + backoff;
                    backoff = (backoff * 2).min(self.opts.reconnect_max);
                    loop {
                        let deadline = self.shutdown.as_ref().map(|s| s.deadline);
                        tokio::select! {
                            _ = time::sleep_until(until) => break,
                            req = requests.recv() => match req {
                                Some(req) => self.on_request(req),
                                None => return,
                            },
                            Ok(()) = state_rx.changed() => {
                                self.latest_state = state_rx.borrow_and_update().clone();
                            }
                            _ = stats_tick.tick() => self.on_stats_tick(),
                            _ = time::sleep_until(deadline.unwrap_or_else(Instant::now)), if deadline.is_some() => {
                                self.finish_shutdown(false);
                            }
                        }
                        if self.finished {
                            return;
                        }
                    }
                }
            }
            if self.finished {
                return;
            }
        }
    }

    fn update_link(&self, f: impl FnOnce(&mut Link)) {
        self.link.send_modify(f);
    }

    fn note_error(&self, msg: String) {
        tracing::warn!("{msg}");
        self.update_link(|l| l.last_error = Some(msg));
    }

    fn refresh_outbox_len(&self) {
        match self.outbox.len() {
            Ok(n) => self.update_link(|l| l.outbox_len = n),
            Err(e) => self.note_error(e.to_string()),
        }
    }

    fn on_request(&mut self, req: Request) {
        match req {
            Request::Summary(summary, season, event, reply) => {
                let r = self.store_summary(&summary, season.as_deref(), event.map(|e| *e));
                if r.is_ok() {
                    self.refresh_outbox_len();
                }
                // The caller may have given up waiting; the rows are stored either way.
                let _ = reply.send(r);
                self.send_rows();
            }
            Request::Record(event, reply) => {
                let _ = reply.send(self.record_event(*event));
            }
            Request::Season(season) => {
                let stored = self
                    .topics
                    .season(&season.plot_id)
                    .and_then(|topic| self.outbox.enqueue(&season.msg_id, &topic, &season.to_json(), true));
                match stored {
                    Ok(_) => {
                        self.refresh_outbox_len();
                        self.send_rows();
                    }
                    Err(e) => tracing::warn!("season of {} not stored: {e}", season.plot_id),
                }
            }
            Request::Event(event) if kinds::is_recorded(&event.kind) => {
                let _ = self.record_event(event);
            }
            Request::Event(event) => self.send_event(&event),
            Request::Shutdown(reply) => {
                let deadline = Instant::now() + self.opts.shutdown_timeout;
                self.shutdown = Some(ShutdownState { reply, deadline });
                if !self.connected || !self.opts.announce {
                    // Nothing to announce to (or not ours to announce): end now; the broker
                    // keeps the will `offline`, if there is one.
                    self.finish_shutdown(true);
                } else if !self.publish(Tag::Stopped, &self.topics.status(), true, Status::Stopped.as_str()) {
                    self.finish_shutdown(false);
                }
            }
        }
    }

    /// Hands one QoS 1 publish to rumqttc; false when its request queue is full.
    fn publish(&mut self, tag: Tag, topic: &str, retain: bool, payload: impl Into<Vec<u8>>) -> bool {
        match self.client.try_publish(topic, QoS::AtLeastOnce, retain, payload) {
            Ok(()) => {
                self.sent.push_back(tag);
                true
            }
            Err(e) => {
                tracing::warn!("MQTT publish to {topic} not queued: {e}");
                false
            }
        }
    }

    /// The outbox id of a recorded event: its own `msg_id`, else a new
    /// `<client_id>:event:<ms>:<n>`.
    fn event_msg_id(&mut self, event: &mut EventPayload) -> String {
        self.events_recorded += 1;
        let n = self.events_recorded;
        let ms = event.at.unix_timestamp_nanos() / 1_000_000;
        event.msg_id.get_or_insert_with(|| format!("{}:event:{ms}:{n}", self.opts.client_id)).clone()
    }

    /// Stores a summary and the recorded event that goes with it in one transaction.
    fn store_summary(
        &mut self,
        summary: &PlotSummary,
        season: Option<&PlotSeason>,
        event: Option<EventPayload>,
    ) -> Result<()> {
        // A reprocessed result goes beside the night's own, not retained: the retained summary
        // stays the latest night's.
        let (topic, retain) = match &summary.result_version {
            None => (self.topics.summary(&summary.plot_id)?, true),
            Some(_) => (self.topics.reprocessed(&summary.plot_id)?, false),
        };
        let payload = summary.to_json();
        let mut rows = vec![Message { msg_id: &summary.msg_id, topic: &topic, payload: &payload, retain }];
        let season = match season {
            Some(s) => Some((s.msg_id.as_str(), self.topics.season(&s.plot_id)?, s.to_json())),
            None => None,
        };
        if let Some((id, topic, json)) = &season {
            rows.push(Message { msg_id: id, topic, payload: json, retain: true });
        }
        let stored_event = event.map(|mut e| {
            let id = self.event_msg_id(&mut e);
            (id, e.to_json())
        });
        let events_topic = self.topics.events();
        if let Some((id, json)) = &stored_event {
            rows.push(Message { msg_id: id, topic: &events_topic, payload: json, retain: false });
        }
        self.outbox.enqueue_all(&rows).map(|_| ())
    }

    /// Stores a recorded event in the outbox (it leaves on PUBACK, as summaries do); if the
    /// outbox cannot take it, it is still sent best effort and the error returned.
    fn record_event(&mut self, mut event: EventPayload) -> Result<()> {
        let id = self.event_msg_id(&mut event);
        match self.outbox.enqueue(&id, &self.topics.events(), &event.to_json(), false) {
            Ok(_) => {
                self.refresh_outbox_len();
                self.send_rows();
                Ok(())
            }
            Err(e) => {
                tracing::warn!("event {} not stored ({e}); sending it best effort", event.kind);
                self.send_event(&event);
                Err(e)
            }
        }
    }

    fn send_event(&mut self, event: &EventPayload) {
        if !self.connected
            || self.shutdown.is_some()
            || !self.publish(Tag::Other, &self.topics.events(), false, event.to_json())
        {
            self.update_link(|l| l.events_dropped += 1);
        }
    }

    fn send_state(&mut self) {
        if !self.connected || self.shutdown.is_some() {
            return;
        }
        if let Some(state) = &self.latest_state {
            let payload = state.to_json();
            let topic = self.topics.state();
            self.publish(Tag::Other, &topic, true, payload);
        }
    }

    fn on_stats_tick(&mut self) {
        self.refresh_outbox_len();
        self.send_rows();
        let stats = self.stats.borrow().clone();
        let Some(mut stats) = stats else { return };
        if !self.connected || self.shutdown.is_some() {
            self.update_link(|l| l.events_dropped += 1);
            return;
        }
        stats.outbox_len = self.link.borrow().outbox_len;
        let topic = self.topics.stats();
        if !self.publish(Tag::Other, &topic, false, stats.to_json()) {
            self.update_link(|l| l.events_dropped += 1);
        }
    }

    /// Sends waiting outbox rows, oldest first, up to `window` in flight.
    fn send_rows(&mut self) {
        if !self.connected || self.shutdown.is_some() || self.rows_in_flight.len() >= self.opts.window {
            return;
        }
        let entries = match self.outbox.pending(self.opts.window + self.rows_in_flight.len()) {
            Ok(e) => e,
            Err(e) => return self.note_error(e.to_string()),
        };
        for e in entries {
            if self.rows_in_flight.len() >= self.opts.window {
                break;
            }
            if self.rows_in_flight.contains(&e.id) {
                continue;
            }
            if !self.publish(Tag::Row { id: e.id, revision: e.revision }, &e.topic, e.retain, e.payload) {
                break;
            }
            self.rows_in_flight.insert(e.id);
            if let Err(err) = self.outbox.mark_attempt(e.id) {
                self.note_error(err.to_string());
            }
        }
    }

    fn on_event(&mut self, event: Event) {
        match event {
            Event::Incoming(Packet::ConnAck(_)) => self.on_connected(),
            Event::Incoming(Packet::PubAck(ack)) => self.on_puback(ack.pkid),
            Event::Incoming(Packet::Publish(p)) => self.on_message(p),
            Event::Incoming(Packet::SubAck(s)) => {
                // One SUBSCRIBE per connection: `cmd/scan` first, then the discovery birth topic.
                let refused = |i: usize| matches!(s.return_codes.get(i), Some(SubscribeReasonCode::Failure));
                if refused(0) {
                    self.note_error(format!("broker refused the subscription to {}", self.topics.cmd_scan()));
                } else {
                    self.update_link(|l| l.subscribed = true);
                }
                if let (true, Some(d)) = (refused(1), &self.opts.discovery) {
                    self.note_error(format!("broker refused the subscription to {}", d.birth_topic()));
                }
            }
            Event::Outgoing(Outgoing::Publish(pkid)) => {
                let tag = match self.collided.take().or_else(|| self.sent.pop_front()) {
                    Some(t) => t,
                    None => {
                        tracing::warn!("MQTT publish {pkid} was not made by this task");
                        return;
                    }
                };
                if pkid != 0 {
                    self.inflight.insert(pkid, tag);
                }
                self.send_discovery();
            }
            Event::Outgoing(Outgoing::AwaitAck(_)) => self.collided = self.sent.pop_front(),
            Event::Outgoing(Outgoing::Disconnect) if self.shutdown.is_some() => self.finish_shutdown(true),
            _ => {}
        }
    }

    fn on_connected(&mut self) {
        self.connected = true;
        self.failures = 0;
        self.sent.clear();
        self.collided = None;
        self.inflight.clear();
        self.rows_in_flight.clear();
        tracing::info!("MQTT connected to {} as {:?}", self.opts.broker, self.opts.client_id);
        self.update_link(|l| {
            l.connected = true;
            l.connects += 1;
        });
        if self.opts.announce {
            let status = self.topics.status();
            self.publish(Tag::Other, &status, true, Status::Online.as_str());
            let mut filters = vec![rumqttc::SubscribeFilter::new(self.topics.cmd_scan(), QoS::AtLeastOnce)];
            if let Some(d) = &self.opts.discovery {
                filters.push(rumqttc::SubscribeFilter::new(d.birth_topic().to_string(), QoS::AtLeastOnce));
            }
            if let Err(e) = self.client.try_subscribe_many(filters) {
                self.note_error(format!("cannot subscribe to {}: {e}", self.topics.cmd_scan()));
            }
        }
        self.send_state();
        self.refresh_outbox_len();
        self.send_rows();
        self.discovery_next = 0;
        self.send_discovery();
    }

    /// Hands the next discovery documents to rumqttc while its queue is short; called again
    /// whenever rumqttc takes a publish from the queue.
    fn send_discovery(&mut self) {
        let Some(d) = self.opts.discovery.clone() else { return };
        while self.connected && self.shutdown.is_none() && self.sent.len() < DISCOVERY_BATCH {
            let Some(e) = d.entries().get(self.discovery_next) else { return };
            if !self.publish(Tag::Other, &e.topic, true, e.payload.clone()) {
                return;
            }
            self.discovery_next += 1;
        }
    }

    fn on_puback(&mut self, pkid: u16) {
        match self.inflight.remove(&pkid) {
            Some(Tag::Row { id, revision }) => {
                self.rows_in_flight.remove(&id);
                // One link update for both figures, so watchers never see one without the other.
                match self.outbox.acknowledge(id, revision).and_then(|d| Ok((d, self.outbox.len()?))) {
                    Ok((deleted, n)) => self.update_link(|l| {
                        l.delivered += u64::from(deleted);
                        l.outbox_len = n;
                    }),
                    Err(e) => self.note_error(e.to_string()),
                }
                self.send_rows();
            }
            Some(Tag::Stopped) => {
                if let Err(e) = self.client.try_disconnect() {
                    tracing::warn!("MQTT disconnect not queued: {e}");
                    self.finish_shutdown(false);
                }
            }
            Some(Tag::Other) | None => {}
        }
    }

    fn on_message(&mut self, p: Publish) {
        if let Some(d) = &self.opts.discovery {
            if p.topic == d.birth_topic() {
                if p.payload.as_ref() == b"online" {
                    tracing::info!("Home Assistant is online; sending the discovery documents again");
                    self.discovery_next = 0;
                    self.send_discovery();
                }
                return;
            }
        }
        if p.topic != self.topics.cmd_scan() {
            tracing::debug!("MQTT message on unexpected topic {} ignored", p.topic);
            return;
        }
        match parse_scan_command(&p.payload, p.retain, self.opts.max_command_bytes) {
            Ok(cmd) => match self.commands.try_send(cmd) {
                Ok(()) => self.update_link(|l| l.commands_taken += 1),
                Err(e) => {
                    self.update_link(|l| l.commands_dropped += 1);
                    let why = match e {
                        mpsc::error::TrySendError::Full(_) => "the daemon's command queue is full",
                        mpsc::error::TrySendError::Closed(_) => "the daemon no longer takes commands",
                    };
                    tracing::warn!("cmd/scan dropped: {why}");
                    self.send_event(&EventPayload::new(
                        kinds::COMMAND_DROPPED,
                        Severity::Warning,
                        format!("cmd/scan dropped: {why}"),
                    ));
                }
            },
            Err(reason) => {
                self.update_link(|l| l.commands_rejected += 1);
                tracing::warn!("cmd/scan rejected: {reason}");
                self.send_event(&EventPayload::new(
                    kinds::COMMAND_REJECTED,
                    Severity::Warning,
                    format!("cmd/scan rejected: {reason}"),
                ));
            }
        }
    }

    fn on_connection_error(&mut self, eventloop: &mut EventLoop, e: ConnectionError) {
        let was_connected = self.connected;
        self.connected = false;
        // Events rumqttc read before the error still count (acks of delivered summaries,
        // commands); nothing new is sent while `connected` is false.
        let stale: Vec<Event> = eventloop.state.events.drain(..).collect();
        for event in stale {
            self.on_event(event);
        }
        self.sent.clear();
        self.collided = None;
        self.inflight.clear();
        self.rows_in_flight.clear();
        self.failures = self.failures.saturating_add(1);
        let msg = if was_connected {
            format!("MQTT connection to {} lost: {e}", self.opts.broker)
        } else {
            format!("MQTT broker {} unreachable: {e}", self.opts.broker)
        };
        if was_connected || self.failures == 1 {
            tracing::warn!("{msg}");
        } else {
            tracing::debug!("{msg}");
        }
        self.update_link(|l| {
            l.connected = false;
            l.subscribed = false;
            l.last_error = Some(msg);
        });
        if self.shutdown.is_some() {
            self.finish_shutdown(false);
        }
    }

    /// Answers the pending shutdown (acknowledged or not) and ends the task.
    fn finish_shutdown(&mut self, acknowledged: bool) {
        if let Some(s) = self.shutdown.take() {
            let r = if acknowledged {
                Ok(())
            } else {
                Err(PublishError::NotAcknowledged {
                    what: "status `stopped`",
                    timeout: self.opts.shutdown_timeout,
                })
            };
            let _ = s.reply.send(r);
        }
        self.finished = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> PublisherOptions {
        PublisherOptions::from_config(&MqttConfig::default(), "rig1", "/nonexistent/outbox.sqlite").unwrap()
    }

    #[test]
    fn defaults_from_config() {
        let o = opts();
        assert_eq!(o.broker, BrokerUrl { host: "127.0.0.1".into(), port: 1883, tls: false });
        assert_eq!((o.client_id.as_str(), o.keep_alive), ("wheatd", Duration::from_secs(30)));
        assert_eq!(o.topics.status(), "wheat3dgs/rig1/status");
        assert_eq!((o.stats_interval, o.window), (Duration::from_secs(60), 8));
    }

    #[test]
    fn bad_config_values_are_errors_not_panics() {
        let mut cfg = MqttConfig { url: "mqtt//x".into(), ..MqttConfig::default() };
        let e = PublisherOptions::from_config(&cfg, "r", "o.db").unwrap_err().to_string();
        assert!(e.starts_with("invalid MQTT broker URL \"mqtt//x\""), "{e}");
        cfg.url = MqttConfig::default().url;
        cfg.client_id = String::new();
        assert!(PublisherOptions::from_config(&cfg, "r", "o.db")
            .unwrap_err()
            .to_string()
            .contains("client_id"));
        cfg.client_id = "wheatd".into();
        cfg.keepalive_s = 70_000;
        assert!(PublisherOptions::from_config(&cfg, "r", "o.db")
            .unwrap_err()
            .to_string()
            .contains("keepalive_s"));
        cfg.keepalive_s = 0;
        assert!(PublisherOptions::from_config(&cfg, "r", "o.db").is_ok(), "0 turns keep-alive off");
        assert!(PublisherOptions::from_config(&cfg, "r/1", "o.db")
            .unwrap_err()
            .to_string()
            .contains("rig id"));

        for f in [
            (|o: &mut PublisherOptions| o.keep_alive = Duration::from_millis(500))
                as fn(&mut PublisherOptions),
            |o| o.reconnect_min = Duration::ZERO,
            |o| o.reconnect_max = Duration::from_millis(1),
            |o| o.connect_timeout = Duration::from_millis(10),
            |o| o.stats_interval = Duration::ZERO,
            |o| o.window = 0,
            |o| o.command_capacity = 0,
        ] {
            let mut o = opts();
            f(&mut o);
            assert!(matches!(o.validate(), Err(PublishError::BadOption { .. })), "{o:?}");
        }
    }

    /// A worker on a real outbox whose rumqttc client is never polled: its events are fed by
    /// hand, in the order rumqttc would report them.
    fn worker(dir: &std::path::Path) -> (Worker, EventLoop, watch::Receiver<Link>) {
        let mut o = opts();
        o.outbox_path = dir.join("o.db");
        let outbox = Outbox::open(&o.outbox_path).unwrap();
        let (client, eventloop) = AsyncClient::new(MqttOptions::new("t", "127.0.0.1", 1), 128);
        let (cmd_tx, _cmd_rx) = mpsc::channel(1);
        let (link_tx, link_rx) = watch::channel(Link::default());
        let (_stats_tx, stats_rx) = watch::channel(None);
        (Worker::new(o, outbox, client, cmd_tx, link_tx, stats_rx), eventloop, link_rx)
    }

    fn out(pkid: u16) -> Event {
        Event::Outgoing(Outgoing::Publish(pkid))
    }

    fn ack(pkid: u16) -> Event {
        Event::Incoming(Packet::PubAck(rumqttc::PubAck::new(pkid)))
    }

    fn waiting(w: &Worker) -> Vec<String> {
        w.outbox.pending(100).unwrap().into_iter().map(|e| e.msg_id).collect()
    }

    #[test]
    fn pubacks_are_matched_to_rows_by_packet_id_in_request_order() {
        let dir = tempfile::tempdir().unwrap();
        let (mut w, mut eventloop, link) = worker(dir.path());
        for m in ["a", "b", "c"] {
            w.outbox.enqueue(m, &format!("t/{m}"), m.as_bytes(), true).unwrap();
        }
        w.on_event(Event::Incoming(Packet::ConnAck(rumqttc::ConnAck::new(
            rumqttc::ConnectReturnCode::Success,
            false,
        ))));
        // Requests made on connect: status, then the rows oldest first (subscribe is no publish).
        assert_eq!(w.sent.len(), 4, "{:?}", w.sent);
        assert_eq!(w.outbox.get(1).unwrap().unwrap().attempts, 1);
        w.on_event(out(1)); // status
        w.on_event(out(2)); // a
        w.on_event(Event::Outgoing(Outgoing::AwaitAck(3))); // b held back on a collision
        w.on_event(ack(1));
        assert_eq!(waiting(&w), ["a", "b", "c"], "the status PUBACK deletes no row");
        w.on_event(out(3)); // the collision resolved: b goes out as 3
        w.on_event(out(4)); // c
        w.on_event(ack(4));
        assert_eq!(waiting(&w), ["a", "b"]);
        w.on_event(ack(2));
        assert_eq!(waiting(&w), ["b"]);
        assert_eq!((link.borrow().delivered, link.borrow().outbox_len), (2, 1));
        w.on_event(ack(9));
        assert_eq!(waiting(&w), ["b"], "an unknown packet id deletes nothing");

        // The connection drops with b's PUBACK already read: it still counts; then nothing is
        // in flight and the map is empty, so a late id cannot hit a row.
        eventloop.state.events.push_back(ack(3));
        w.on_connection_error(&mut eventloop, ConnectionError::NetworkTimeout);
        assert!(waiting(&w).is_empty());
        assert!(w.inflight.is_empty() && w.sent.is_empty() && w.rows_in_flight.is_empty());
        let l = link.borrow().clone();
        assert!(
            !l.connected && l.delivered == 3 && l.last_error.as_deref().unwrap().contains("lost"),
            "{l:?}"
        );
    }

    #[test]
    fn rows_unacknowledged_at_disconnect_are_sent_again_on_reconnect() {
        let dir = tempfile::tempdir().unwrap();
        let (mut w, mut eventloop, _link) = worker(dir.path());
        w.outbox.enqueue("a", "t/a", b"a", true).unwrap();
        let connack = || {
            Event::Incoming(Packet::ConnAck(rumqttc::ConnAck::new(
                rumqttc::ConnectReturnCode::Success,
                false,
            )))
        };
        w.on_event(connack());
        w.on_event(out(1));
        w.on_event(out(2));
        w.on_connection_error(&mut eventloop, ConnectionError::NetworkTimeout);
        // While disconnected a new summary is stored but nothing is sent.
        let before = w.sent.len();
        w.outbox.enqueue("b", "t/b", b"b", true).unwrap();
        w.send_rows();
        assert_eq!(w.sent.len(), before);
        w.on_event(connack());
        assert_eq!(w.sent.iter().filter(|t| matches!(t, Tag::Row { .. })).count(), 2, "{:?}", w.sent);
        assert_eq!(w.outbox.get(1).unwrap().unwrap().attempts, 2, "a is sent a second time");
    }

    /// A handle whose task is not running: requests wait in its queue for the test to read.
    fn stalled_publisher() -> (Publisher, mpsc::Receiver<Request>) {
        let (requests, rx) = mpsc::channel(4);
        let (state, _) = watch::channel(None);
        let (stats, _) = watch::channel(None);
        let (_, link) = watch::channel(Link::default());
        let topics = opts().topics;
        (Publisher { requests, state, stats, link, topics, task: None }, rx)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 1)]
    async fn recorded_events_wait_for_a_full_queue_and_best_effort_ones_are_dropped() {
        let (p, mut rx) = stalled_publisher();
        for i in 0..4 {
            p.publish_event(EventPayload::new("retry", Severity::Info, format!("filler {i}"))).unwrap();
        }
        // The queue is full: a best-effort event is dropped, a recorded one waits.
        p.publish_event(EventPayload::new("retry", Severity::Info, "dropped")).unwrap();
        p.publish_event(EventPayload::new("disk_low", Severity::Warning, "kept")).unwrap();
        let mut seen = Vec::new();
        while let Ok(Some(r)) = tokio::time::timeout(Duration::from_secs(5), rx.recv()).await {
            if let Request::Event(e) = r {
                seen.push(e.message);
            }
            if seen.len() == 5 {
                break;
            }
        }
        assert_eq!(seen, ["filler 0", "filler 1", "filler 2", "filler 3", "kept"]);
        // From a thread outside the runtime it blocks until there is room instead.
        let (p, mut rx) = stalled_publisher();
        for i in 0..4 {
            p.publish_event(EventPayload::new("retry", Severity::Info, format!("filler {i}"))).unwrap();
        }
        let sender = std::thread::spawn(move || {
            p.publish_event(EventPayload::new("camera_lost", Severity::Warning, "waited")).unwrap();
        });
        let mut last = String::new();
        for _ in 0..5 {
            if let Some(Request::Event(e)) = rx.recv().await {
                last = e.message;
            }
        }
        sender.join().unwrap();
        assert_eq!(last, "waited");
    }

    #[test]
    fn start_outside_a_runtime_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let mut o = opts();
        o.outbox_path = dir.path().join("o.db");
        assert!(matches!(Publisher::start(o), Err(PublishError::NoRuntime)));
    }

    #[test]
    fn start_with_a_bad_outbox_fails_before_spawning() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("o.db");
        std::fs::write(&path, "not sqlite, not sqlite, not sqlite, not sqlite, not sqlite").unwrap();
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let mut o = opts();
        o.outbox_path = path;
        let e = rt.block_on(async { Publisher::start(o).map(|_| ()) }).unwrap_err().to_string();
        assert!(e.starts_with("outbox "), "{e}");
    }
}
