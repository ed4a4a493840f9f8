//! The rig motion bridges against real peers: the `mqtt` bridge against a real `mosquitto`
//! (started per test on a free port) with a simulated controller on the goal topic; the
//! `command` bridge with a small shell script. Arrival, wrong position, controller error,
//! stale replies, timeout, failure exit codes and unparsable output. Every wait is bounded;
//! nothing asserts on wall-clock time.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

use rumqttc::{Client, Event, MqttOptions, Packet, QoS};
use wheat3dgs::rig::{CommandRig, CommandRigSettings, MqttRig, MqttRigSettings};
use wheat3dgs_hal::{ErrorKind, MoveRequest, Rig, SystemClock};

const WAIT: Duration = Duration::from_secs(20);

#[path = "broker/mod.rs"]
mod broker;
use broker::{free_port, Broker};

/// How the simulated controller answers a goal.
#[derive(Clone, Copy)]
enum Behaviour {
    /// Arrive 2 mm off the target (inside a 5 mm tolerance).
    Arrive,
    /// Arrive 5 cm off the target.
    Wrong,
    /// First a reply for another move, then the right one.
    StaleThenArrive,
    /// Report a drive fault.
    Fault,
    /// Never answer.
    Silent,
}

/// A controller on the broker: answers goals per `behaviour`, forwards stop requests.
fn controller(
    url_port: u16,
    behaviour: Behaviour,
) -> (mpsc::Receiver<String>, std::thread::JoinHandle<()>, Client) {
    let mut opts = MqttOptions::new(format!("ctl-{url_port}"), "127.0.0.1", url_port);
    opts.set_keep_alive(Duration::from_secs(5));
    let (client, mut conn) = Client::new(opts, 32);
    let (tx, rx) = mpsc::channel();
    let c2 = client.clone();
    let h = std::thread::spawn(move || {
        for ev in conn.iter() {
            match ev {
                Ok(Event::Incoming(Packet::ConnAck(_))) => {
                    c2.subscribe("ctl/goal", QoS::AtLeastOnce).expect("subscribe goal");
                    c2.subscribe("ctl/stop", QoS::AtLeastOnce).expect("subscribe stop");
                }
                Ok(Event::Incoming(Packet::SubAck(_))) => {
                    let _ = tx.send("ready".to_string());
                }
                Ok(Event::Incoming(Packet::Publish(p))) if p.topic == "ctl/stop" => {
                    let _ = tx.send("stop".to_string());
                }
                Ok(Event::Incoming(Packet::Publish(p))) if p.topic == "ctl/goal" => {
                    let goal: serde_json::Value = serde_json::from_slice(&p.payload).expect("goal is JSON");
                    let id = goal["move_id"].as_u64().expect("move_id");
                    let t: Vec<f64> = goal["target_m"]
                        .as_array()
                        .expect("target")
                        .iter()
                        .map(|v| v.as_f64().expect("number"))
                        .collect();
                    let reply = |dz: f64, id: u64| {
                        serde_json::json!({"move_id": id, "position_m": [t[0], t[1], t[2] + dz]}).to_string()
                    };
                    let msgs: Vec<String> = match behaviour {
                        Behaviour::Arrive => vec![reply(0.002, id)],
                        Behaviour::Wrong => vec![reply(0.05, id)],
                        Behaviour::StaleThenArrive => vec![reply(0.3, id + 100), reply(0.001, id)],
                        Behaviour::Fault => {
                            vec![serde_json::json!({"move_id": id, "error": "cable 3 slack"}).to_string()]
                        }
                        Behaviour::Silent => vec![],
                    };
                    for m in msgs {
                        c2.publish("ctl/arrived", QoS::AtLeastOnce, false, m.into_bytes()).expect("publish");
                    }
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
    });
    assert_eq!(rx.recv_timeout(WAIT).ok().as_deref(), Some("ready"), "controller subscribed");
    let _ = rx.recv_timeout(Duration::from_millis(500)); // the second SubAck
    (rx, h, client)
}

fn mqtt_settings(url: String) -> MqttRigSettings {
    MqttRigSettings {
        url,
        client_id: "bridge".into(),
        goal_topic: "ctl/goal".into(),
        arrival_topic: "ctl/arrived".into(),
        stop_topic: Some("ctl/stop".into()),
        connect_timeout_s: 10.0,
        travel_min_m: [0.0, 0.0, 0.0],
        travel_max_m: [3.0, 10.0, 3.0],
        home_m: [0.0, 0.0, 2.0],
    }
}

fn request(timeout: Duration) -> MoveRequest {
    MoveRequest::new([1.0, 2.0, 1.5], 0.005, timeout)
}

#[test]
fn mqtt_bridge_arrives_within_tolerance_and_ignores_stale_replies() {
    let broker = Broker::start();
    for behaviour in [Behaviour::Arrive, Behaviour::StaleThenArrive] {
        let (_rx, h, ctl) = controller(broker.port, behaviour);
        let mut rig = MqttRig::connect("rig1", mqtt_settings(broker.url()), Arc::new(SystemClock::new()))
            .expect("connect");
        let a = rig.move_to(&request(WAIT)).expect("arrives");
        assert!(a.error_m <= 0.005 && a.error_m > 0.0, "{a:?}");
        assert!((a.position_m[2] - 1.5).abs() < 0.003, "{a:?}");
        assert_eq!(rig.position().expect("last reported"), a.position_m);
        // A second move gets a new id and its own answer.
        let b = rig.move_to(&MoveRequest::new([2.0, 3.0, 1.0], 0.005, WAIT)).expect("second move");
        assert!((b.position_m[0] - 2.0).abs() < 1e-9, "{b:?}");
        drop(rig);
        ctl.disconnect().expect("disconnect");
        h.join().expect("controller thread");
    }
}

#[test]
fn mqtt_bridge_rejects_a_wrong_position_and_a_controller_fault() {
    let broker = Broker::start();
    let (_rx, h, ctl) = controller(broker.port, Behaviour::Wrong);
    let mut rig =
        MqttRig::connect("rig1", mqtt_settings(broker.url()), Arc::new(SystemClock::new())).expect("connect");
    let e = rig.move_to(&request(WAIT)).expect_err("5 cm off");
    assert_eq!(e.kind(), ErrorKind::Other, "{e}");
    assert!(e.message().contains("50.0 mm from the target"), "{e}");
    drop(rig);
    ctl.disconnect().expect("disconnect");
    h.join().expect("controller");

    let (_rx, h, ctl) = controller(broker.port, Behaviour::Fault);
    let mut rig =
        MqttRig::connect("rig1", mqtt_settings(broker.url()), Arc::new(SystemClock::new())).expect("connect");
    let e = rig.move_to(&request(WAIT)).expect_err("fault");
    assert_eq!(e.kind(), ErrorKind::Other);
    assert!(e.message().contains("cable 3 slack"), "{e}");
    // Outside the travel box: refused before anything is published.
    let e = rig.move_to(&MoveRequest::new([5.0, 0.0, 1.0], 0.005, WAIT)).expect_err("outside");
    assert_eq!(e.kind(), ErrorKind::InvalidConfig);
    drop(rig);
    ctl.disconnect().expect("disconnect");
    h.join().expect("controller");
}

#[test]
fn mqtt_bridge_times_out_and_sends_stop_when_nobody_answers() {
    let broker = Broker::start();
    let (rx, h, ctl) = controller(broker.port, Behaviour::Silent);
    let mut rig =
        MqttRig::connect("rig1", mqtt_settings(broker.url()), Arc::new(SystemClock::new())).expect("connect");
    let e = rig.move_to(&request(Duration::from_millis(500))).expect_err("silent");
    assert_eq!(e.kind(), ErrorKind::Timeout, "{e}");
    assert!(e.message().contains("no arrival for move 1"), "{e}");
    let got_stop =
        (0..40).any(|_| rx.recv_timeout(Duration::from_millis(500)).ok().as_deref() == Some("stop"));
    assert!(got_stop, "the bridge asks the controller to stop after a timeout");
    assert_eq!(rig.position().err().map(|e| e.kind()), Some(ErrorKind::Other), "no position known yet");
    drop(rig);
    ctl.disconnect().expect("disconnect");
    h.join().expect("controller");
}

#[test]
fn mqtt_bridge_without_a_broker_is_disconnected() {
    let port = free_port();
    let s = MqttRigSettings { connect_timeout_s: 1.0, ..mqtt_settings(format!("mqtt://127.0.0.1:{port}")) };
    let e = MqttRig::connect("rig1", s, Arc::new(SystemClock::new())).err().expect("no broker");
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    assert!(e.message().contains("no connection to the broker"), "{e}");
}

/// The command-bridge test controller: `rigctl MODE VERB ARGS..`.
const SCRIPT: &str = r#"#!/bin/sh
mode=$1; shift
verb=$1; shift
case "$mode" in
  fail) echo "moving" ; echo "drive fault: cable 2 overload" >&2; exit 3 ;;
  slow) exec sleep 30 ;;
  garbage) echo "ready"; exit 0 ;;
esac
case "$verb" in
  move)
    if [ "$mode" = off ]; then z=$(awk -v z="$3" 'BEGIN { print z + 0.05 }'); else z=$3; fi
    echo "moving to $1 $2 $3"
    echo "[$1, $2, $z]" ;;
  home) echo "0 0 2" ;;
  position) echo "1.0,2.0,1.5" ;;
  stop) exit 0 ;;
  *) echo "unknown verb $verb" >&2; exit 64 ;;
esac
"#;

fn command_rig(dir: &Path, mode: &str) -> CommandRig {
    let path = dir.join("rigctl");
    if !path.exists() {
        std::fs::write(&path, SCRIPT).expect("write script");
    }
    // The script runs through /bin/sh rather than being executed itself: a file this process
    // has just written can still be open for writing in a child forked by a parallel test,
    // and exec'ing it then fails with ETXTBSY ("Text file busy").
    let s = CommandRigSettings {
        program: PathBuf::from("/bin/sh"),
        args: vec![path.display().to_string(), mode.to_string()],
        query_timeout_s: 10.0,
        travel_min_m: [0.0, 0.0, 0.0],
        travel_max_m: [3.0, 10.0, 3.0],
        home_m: [0.0, 0.0, 2.0],
    };
    CommandRig::new("rig1", s, Arc::new(SystemClock::new())).expect("settings valid")
}

#[test]
fn command_bridge_success_parses_the_reached_position() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut rig = command_rig(dir.path(), "ok");
    let a = rig.move_to(&request(WAIT)).expect("moves");
    assert_eq!(a.position_m, [1.0, 2.0, 1.5]);
    assert_eq!(a.error_m, 0.0);
    assert_eq!(rig.position().expect("position"), [1.0, 2.0, 1.5]);
    assert_eq!(rig.home(WAIT).expect("home").position_m, [0.0, 0.0, 2.0]);
    rig.stop().expect("stop");
}

#[test]
fn command_bridge_failures_timeouts_and_bad_output_are_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = command_rig(dir.path(), "fail").move_to(&request(WAIT)).expect_err("exit 3");
    assert_eq!(e.kind(), ErrorKind::Other);
    assert!(e.message().contains("failed with code 3: drive fault: cable 2 overload"), "{e}");

    let e = command_rig(dir.path(), "slow").move_to(&request(Duration::from_millis(300))).expect_err("slow");
    assert_eq!(e.kind(), ErrorKind::Timeout, "{e}");
    assert!(e.message().contains("killed"), "{e}");

    let e = command_rig(dir.path(), "garbage").move_to(&request(WAIT)).expect_err("no position");
    assert_eq!(e.kind(), ErrorKind::Other);
    assert!(e.message().contains("found \"ready\""), "{e}");

    let e = command_rig(dir.path(), "off").move_to(&request(WAIT)).expect_err("5 cm off");
    assert!(e.message().contains("50.0 mm from the target"), "{e}");

    let missing = CommandRigSettings {
        program: dir.path().join("nope"),
        args: vec![],
        query_timeout_s: 1.0,
        travel_min_m: [0.0; 3],
        travel_max_m: [1.0; 3],
        home_m: [0.0; 3],
    };
    let e = CommandRig::new("rig1", missing, Arc::new(SystemClock::new())).err().expect("missing program");
    assert_eq!(e.kind(), ErrorKind::InvalidConfig);
    assert!(e.message().contains("program"), "{e}");
}
