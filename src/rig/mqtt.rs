//! The `mqtt` rig bridge: a move is a goal message on a configured topic, answered by the
//! controller's arrival message on another.
//!
//! Messages (JSON, QoS 1, not retained):
//! - goal, to `goal_topic`: `{"move_id": 7, "target_m": [x, y, z], "tolerance_m": 0.005}`;
//! - arrival, on `arrival_topic`: `{"move_id": 7, "position_m": [x, y, z]}`, or with
//!   `"error": "text"` when the controller could not complete the move. `move_id` may be left
//!   out by simple controllers; an arrival with another `move_id` (a stale one) is ignored;
//! - stop, to `stop_topic` when configured: `{"stop": true}`, sent by [`Rig::stop`] and when a
//!   move times out.
//!
//! The MQTT connection runs on its own thread (rumqttc's blocking client); arrivals reach the
//! rig through a channel, so every wait is bounded by the move's timeout.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use rumqttc::{Client, Event, MqttOptions, Packet, QoS};
use serde::{Deserialize, Serialize};
use wheat3dgs_hal::{Arrival, Clock, ConfigIssue, HalError, MoveRequest, Rig, RigInfo};

use super::{check_reached, TravelLimits};
use crate::publish::BrokerUrl;

/// Settings of the `mqtt` bridge (`rig.motion.mqtt` in the daemon config).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MqttRigSettings {
    /// Broker URL of the controller, `mqtt://host:port`.
    pub url: String,
    /// MQTT client id of the bridge.
    #[serde(default = "default_client_id")]
    pub client_id: String,
    /// Topic the goal position is published to.
    pub goal_topic: String,
    /// Topic the controller reports arrival on.
    pub arrival_topic: String,
    /// Topic a stop request is published to; without it [`Rig::stop`] is `NotSupported`.
    #[serde(default)]
    pub stop_topic: Option<String>,
    /// How long opening the bridge waits for the broker, seconds.
    #[serde(default = "default_connect_timeout_s")]
    pub connect_timeout_s: f64,
    /// Lower corner of the reachable box, metres.
    pub travel_min_m: [f64; 3],
    /// Upper corner of the reachable box, metres.
    pub travel_max_m: [f64; 3],
    /// Home position, metres.
    pub home_m: [f64; 3],
}

fn default_client_id() -> String {
    "wheatd-rig".into()
}
fn default_connect_timeout_s() -> f64 {
    10.0
}

fn topic_ok(t: &str) -> bool {
    !t.is_empty() && !t.contains('#') && !t.contains('+')
}

impl MqttRigSettings {
    /// The travel box and home.
    pub fn limits(&self) -> TravelLimits {
        TravelLimits { travel_min_m: self.travel_min_m, travel_max_m: self.travel_max_m, home_m: self.home_m }
    }

    /// Problems, keys relative to this struct.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut v = self.limits().validate();
        match BrokerUrl::parse(&self.url) {
            Ok(u) if u.tls => {
                v.push(ConfigIssue::new("url", "TLS (mqtts://) is not supported by the rig bridge"))
            }
            Ok(_) => {}
            Err(e) => v.push(ConfigIssue::new("url", e.to_string())),
        }
        if self.client_id.is_empty() {
            v.push(ConfigIssue::new("client_id", "must not be empty"));
        }
        for (key, t) in [
            ("goal_topic", Some(&self.goal_topic)),
            ("arrival_topic", Some(&self.arrival_topic)),
            ("stop_topic", self.stop_topic.as_ref()),
        ] {
            if let Some(t) = t {
                if !topic_ok(t) {
                    v.push(ConfigIssue::new(
                        key,
                        format!("must be a non-empty topic without wildcards, found {t:?}"),
                    ));
                }
            }
        }
        if self.goal_topic == self.arrival_topic {
            v.push(ConfigIssue::new("arrival_topic", "must differ from goal_topic"));
        }
        if !(self.connect_timeout_s > 0.0 && self.connect_timeout_s.is_finite()) {
            v.push(ConfigIssue::new(
                "connect_timeout_s",
                format!("must be > 0, found {}", self.connect_timeout_s),
            ));
        }
        v
    }
}

/// A goal message.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GoalMessage {
    /// Increasing per bridge; echoed in the arrival.
    pub move_id: u64,
    /// Target, metres.
    pub target_m: [f64; 3],
    /// Accepted distance to the target, metres.
    pub tolerance_m: f64,
}

/// An arrival message.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArrivalMessage {
    /// The goal this answers; absent for controllers that do not echo it.
    #[serde(default)]
    pub move_id: Option<u64>,
    /// Reached position, metres (may be absent with `error`).
    #[serde(default)]
    pub position_m: Option<[f64; 3]>,
    /// The controller's failure message.
    #[serde(default)]
    pub error: Option<String>,
}

enum Incoming {
    Ready,
    Arrival(Result<ArrivalMessage, String>),
    Down(String),
}

/// A rig driven over MQTT.
pub struct MqttRig {
    info: RigInfo,
    settings: MqttRigSettings,
    clock: Arc<dyn Clock>,
    client: Client,
    rx: Receiver<Incoming>,
    io: Option<JoinHandle<()>>,
    closing: Arc<AtomicBool>,
    next_move: u64,
    last_position: Option<[f64; 3]>,
    link_error: Option<String>,
}

impl MqttRig {
    /// Connects to the broker and subscribes to the arrival topic. `InvalidConfig` for bad
    /// settings, `Disconnected` when the broker does not answer within `connect_timeout_s`.
    pub fn connect(id: &str, settings: MqttRigSettings, clock: Arc<dyn Clock>) -> Result<Self, HalError> {
        let issues = settings.validate();
        if !issues.is_empty() {
            return Err(HalError::from_issues(&format!("mqtt rig {id}"), &issues));
        }
        let url = BrokerUrl::parse(&settings.url)
            .map_err(|e| HalError::invalid_config(format!("mqtt rig {id}: url: {e}")))?;
        let mut opts = MqttOptions::new(settings.client_id.clone(), url.host.clone(), url.port);
        opts.set_keep_alive(Duration::from_secs(10));
        opts.set_clean_session(true);
        let (client, mut connection) = Client::new(opts, 64);
        let (tx, rx) = mpsc::channel();
        let closing = Arc::new(AtomicBool::new(false));
        let sub_client = client.clone();
        let arrival_topic = settings.arrival_topic.clone();
        let stop = Arc::clone(&closing);
        let io = std::thread::Builder::new()
            .name(format!("mqtt-rig-{id}"))
            .spawn(move || {
                for event in connection.iter() {
                    match event {
                        Ok(Event::Incoming(Packet::ConnAck(_))) => {
                            let _ = sub_client.try_subscribe(arrival_topic.clone(), QoS::AtLeastOnce);
                        }
                        Ok(Event::Incoming(Packet::SubAck(_))) => {
                            let _ = tx.send(Incoming::Ready);
                        }
                        Ok(Event::Incoming(Packet::Publish(p))) if p.topic == arrival_topic => {
                            let parsed = serde_json::from_slice::<ArrivalMessage>(&p.payload)
                                .map_err(|e| format!("{:?}: {e}", String::from_utf8_lossy(&p.payload)));
                            let _ = tx.send(Incoming::Arrival(parsed));
                        }
                        Ok(_) => {}
                        Err(e) => {
                            if stop.load(Ordering::SeqCst) {
                                break;
                            }
                            let _ = tx.send(Incoming::Down(e.to_string()));
                            std::thread::sleep(Duration::from_millis(200));
                        }
                    }
                }
            })
            .map_err(|e| HalError::other(format!("mqtt rig {id}: cannot start the MQTT thread: {e}")))?;
        let info = settings.limits().rig_info(
            id,
            &format!(
                "mqtt bridge: {} via {}",
                settings.goal_topic,
                crate::publish::broker::redact_userinfo(&settings.url)
            ),
        );
        let mut rig = MqttRig {
            info,
            clock,
            client,
            rx,
            io: Some(io),
            closing,
            next_move: 1,
            last_position: None,
            link_error: None,
            settings,
        };
        let deadline = Instant::now() + Duration::from_secs_f64(rig.settings.connect_timeout_s);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match rig.rx.recv_timeout(left) {
                Ok(Incoming::Ready) => return Ok(rig),
                Ok(Incoming::Down(e)) => rig.link_error = Some(e),
                Ok(Incoming::Arrival(_)) => {}
                Err(_) => {
                    return Err(HalError::disconnected(format!(
                        "mqtt rig {id}: no connection to the broker at {} within {:.1} s{}",
                        rig.settings.url,
                        rig.settings.connect_timeout_s,
                        rig.link_error.as_deref().map(|e| format!(": {e}")).unwrap_or_default()
                    )))
                }
            }
        }
    }

    fn publish(&self, topic: &str, payload: Vec<u8>) -> Result<(), HalError> {
        self.client.publish(topic, QoS::AtLeastOnce, false, payload).map_err(|e| {
            HalError::disconnected(format!("mqtt rig {}: cannot publish to {topic}: {e}", self.info.id))
        })
    }

    fn go(&mut self, target: [f64; 3], tolerance_m: f64, timeout: Duration) -> Result<Arrival, HalError> {
        let id = self.info.id.clone();
        // Arrivals that came in between moves answer nothing now.
        while let Ok(m) = self.rx.try_recv() {
            self.note(m);
        }
        let move_id = self.next_move;
        self.next_move += 1;
        let goal = GoalMessage { move_id, target_m: target, tolerance_m };
        let payload =
            serde_json::to_vec(&goal).map_err(|e| HalError::other(format!("mqtt rig {id}: {e}")))?;
        let start = self.clock.now();
        let started = Instant::now();
        self.publish(&self.settings.goal_topic.clone(), payload)?;
        let mut ignored: Vec<String> = Vec::new();
        loop {
            let left = timeout.saturating_sub(started.elapsed());
            match self.rx.recv_timeout(left) {
                Ok(Incoming::Arrival(Ok(a))) if a.move_id.is_none_or(|m| m == move_id) => {
                    if let Some(p) = a.position_m {
                        self.last_position = Some(p);
                    }
                    if let Some(err) = a.error {
                        return Err(HalError::other(format!(
                            "rig {id}: controller failed move {move_id}: {err}"
                        )));
                    }
                    let Some(reached) = a.position_m else {
                        return Err(HalError::other(format!(
                            "rig {id}: arrival for move {move_id} has neither position_m nor error"
                        )));
                    };
                    let error_m = check_reached(&id, target, reached, tolerance_m)?;
                    let elapsed = self.clock.now().saturating_sub(start);
                    return Ok(Arrival { position_m: reached, error_m, elapsed, settle_attempts: 1 });
                }
                Ok(Incoming::Arrival(Ok(a))) => {
                    ignored.push(format!("stale arrival for move {}", a.move_id.unwrap_or(0)));
                }
                Ok(Incoming::Arrival(Err(e))) => ignored.push(format!("malformed arrival {e}")),
                Ok(m) => self.note(m),
                Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {
                    if let Some(t) = self.settings.stop_topic.clone() {
                        let _ = self.publish(&t, br#"{"stop":true}"#.to_vec());
                    }
                    let extra = match (ignored.last(), &self.link_error) {
                        (Some(last), _) => format!("; ignored {} message(s), last: {last}", ignored.len()),
                        (None, Some(e)) => format!("; broker link: {e}"),
                        (None, None) => String::new(),
                    };
                    return Err(HalError::timeout(format!(
                        "rig {id}: no arrival for move {move_id} to [{:.4}, {:.4}, {:.4}] m on {} within {:.1} s{extra}",
                        target[0],
                        target[1],
                        target[2],
                        self.settings.arrival_topic,
                        timeout.as_secs_f64()
                    )));
                }
            }
        }
    }

    fn note(&mut self, m: Incoming) {
        match m {
            Incoming::Arrival(Ok(a)) => {
                if let Some(p) = a.position_m {
                    self.last_position = Some(p);
                }
            }
            Incoming::Down(e) => self.link_error = Some(e),
            Incoming::Ready => self.link_error = None,
            Incoming::Arrival(Err(_)) => {}
        }
    }
}

impl Drop for MqttRig {
    fn drop(&mut self) {
        self.closing.store(true, Ordering::SeqCst);
        let _ = self.client.disconnect();
        if let Some(h) = self.io.take() {
            let _ = h.join();
        }
    }
}

impl Rig for MqttRig {
    fn info(&self) -> &RigInfo {
        &self.info
    }

    /// The last position the controller reported (in any arrival message).
    fn position(&mut self) -> Result<[f64; 3], HalError> {
        while let Ok(m) = self.rx.try_recv() {
            self.note(m);
        }
        self.last_position.ok_or_else(|| {
            HalError::other(format!(
                "rig {}: no position reported by the controller yet (no arrival so far)",
                self.info.id
            ))
        })
    }

    fn move_to(&mut self, request: &MoveRequest) -> Result<Arrival, HalError> {
        request.validate()?;
        self.info.check_target(request.target_m)?;
        self.go(request.target_m, request.tolerance_m, request.timeout)
    }

    fn home(&mut self, timeout: Duration) -> Result<Arrival, HalError> {
        // Home has no request tolerance; accept 1 cm (the daemon's default move tolerance).
        self.go(self.info.home_m, 0.01, timeout)
    }

    fn stop(&mut self) -> Result<(), HalError> {
        match self.settings.stop_topic.clone() {
            Some(t) => self.publish(&t, br#"{"stop":true}"#.to_vec()),
            None => Err(HalError::not_supported(format!("rig {}: no stop_topic configured", self.info.id))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> MqttRigSettings {
        toml::from_str(
            "url = \"mqtt://127.0.0.1:1883\"\ngoal_topic = \"rig/goal\"\narrival_topic = \"rig/arrived\"\n\
             travel_min_m = [0.0, 0.0, 0.0]\ntravel_max_m = [2.0, 8.0, 3.0]\nhome_m = [0.0, 0.0, 2.0]",
        )
        .expect("parses")
    }

    #[test]
    fn settings_defaults_and_validation() {
        let s = settings();
        assert_eq!(s.client_id, "wheatd-rig");
        assert!(s.validate().is_empty(), "{:?}", s.validate());
        let bad = MqttRigSettings {
            url: "http://x".into(),
            goal_topic: "rig/#".into(),
            arrival_topic: "rig/#".into(),
            stop_topic: Some(String::new()),
            connect_timeout_s: 0.0,
            ..s
        };
        let keys: Vec<String> = bad.validate().into_iter().map(|i| i.path).collect();
        assert_eq!(
            keys,
            ["url", "goal_topic", "arrival_topic", "stop_topic", "arrival_topic", "connect_timeout_s"]
        );
    }

    #[test]
    fn messages_have_the_documented_shape() {
        let g = GoalMessage { move_id: 7, target_m: [1.0, 2.0, 0.5], tolerance_m: 0.005 };
        assert_eq!(
            serde_json::to_string(&g).expect("serializes"),
            r#"{"move_id":7,"target_m":[1.0,2.0,0.5],"tolerance_m":0.005}"#
        );
        let a: ArrivalMessage = serde_json::from_str(r#"{"position_m":[1,2,0.5]}"#).expect("minimal arrival");
        assert_eq!((a.move_id, a.position_m, a.error), (None, Some([1.0, 2.0, 0.5]), None));
        assert!(serde_json::from_str::<ArrivalMessage>(r#"{"pos":[1,2,3]}"#).is_err(), "unknown key");
    }
}
