//! A second MQTT client for tests: subscribes to a filter (QoS 1) and forwards what it
//! receives; [`Observer::until_marker`] collects what the broker queued before a marker.
#![allow(dead_code)]

use std::time::Duration;

use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use serde_json::Value;
use tokio::sync::mpsc;

use super::broker::free_port;
use wheat3dgs::phenotype::{anova_by_trait, row_summaries};
use wheat3dgs::publish::{PlotSummary, Quality, SummaryInput};
use wheat3dgs::store::heads::HeadRecord;

/// Upper bound of every wait (the CI machine is small and busy).
const WAIT: Duration = Duration::from_secs(20);
/// Where markers go (inside the test rig's prefix, so `<prefix>/#` subscribers see them too).
const MARKER_TOPIC: &str = "wheat3dgs/rig1/zz-marker";

/// A message as a subscriber sees it.
#[derive(Clone, Debug)]
pub struct Msg {
    pub topic: String,
    pub payload: Vec<u8>,
    pub retain: bool,
    pub qos: QoS,
}

impl Msg {
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.payload).unwrap_or_else(|e| panic!("{}: {e}", self.topic))
    }
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.payload).into_owned()
    }
}

/// A second MQTT client subscribed to `filter` (QoS 1), forwarding what it receives.
pub struct Observer {
    pub client: AsyncClient,
    rx: mpsc::UnboundedReceiver<Msg>,
    task: tokio::task::JoinHandle<()>,
    marker_topic: String,
    markers: u32,
}

impl Observer {
    pub async fn connect(port: u16, filter: &str) -> Observer {
        let id = format!("observer-{}", free_port());
        let mut o = MqttOptions::new(id, "127.0.0.1", port);
        o.set_keep_alive(Duration::from_secs(5)).set_max_packet_size(1 << 20, 1 << 20);
        let (client, mut el) = AsyncClient::new(o, 16);
        let (tx, rx) = mpsc::unbounded_channel();
        let (sub_tx, mut sub_rx) = mpsc::unbounded_channel();
        let marker_topic = MARKER_TOPIC.to_string();
        let task = tokio::spawn(async move {
            // Bounded: the test aborts the task on drop; errors back off 100 ms.
            loop {
                match el.poll().await {
                    Ok(Event::Incoming(Packet::Publish(p))) => {
                        let _ = tx.send(Msg {
                            topic: p.topic,
                            payload: p.payload.to_vec(),
                            retain: p.retain,
                            qos: p.qos,
                        });
                    }
                    Ok(Event::Incoming(Packet::SubAck(_))) => {
                        let _ = sub_tx.send(());
                    }
                    Ok(_) => {}
                    Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
                }
            }
        });
        client.subscribe(filter, QoS::AtLeastOnce).await.unwrap();
        client.subscribe(marker_topic.clone(), QoS::AtLeastOnce).await.unwrap();
        for _ in 0..2 {
            tokio::time::timeout(WAIT, sub_rx.recv()).await.expect("observer SUBACK").unwrap();
        }
        Observer { client, rx, task, marker_topic, markers: 0 }
    }

    pub async fn next(&mut self) -> Msg {
        tokio::time::timeout(WAIT, self.rx.recv()).await.expect("no message within WAIT").unwrap()
    }

    /// The next message on `topic`, skipping others.
    pub async fn next_on(&mut self, topic: &str) -> Msg {
        loop {
            let m = self.next().await;
            if m.topic == topic {
                return m;
            }
        }
    }

    /// Everything received until a marker this observer publishes comes back: what the broker
    /// had queued for us before it handled the marker (e.g. the retained messages right after
    /// subscribing), without waiting for a time window.
    pub async fn until_marker(&mut self) -> Vec<Msg> {
        self.markers += 1;
        let tag = format!("marker-{}", self.markers);
        self.client.publish(self.marker_topic.clone(), QoS::AtLeastOnce, false, tag.clone()).await.unwrap();
        let mut seen = Vec::new();
        loop {
            let m = self.next().await;
            if m.topic == self.marker_topic && m.payload == tag.as_bytes() {
                return seen;
            }
            seen.push(m);
        }
    }
}

impl Drop for Observer {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// The summary of `heads` as rig `rig1` publishes it for `scan_id` / `plot_id` (36 views,
/// PSNR 27, captured 2026-06-12 01:00 UTC).
pub fn summary_of(heads: &[HeadRecord], scan_id: &str, plot_id: &str) -> PlotSummary {
    let rows = row_summaries(heads, None);
    let anova = anova_by_trait(heads);
    PlotSummary::new(SummaryInput {
        rig_id: "rig1",
        scan_id,
        plot_id,
        captured_at: time::macros::datetime!(2026-06-12 01:00 UTC),
        n_views: 36,
        rows: &rows,
        anova: &anova,
        quality: Quality { psnr: Some(27.0), ssim: Some(0.8), views_used: 36, ..Quality::default() },
        warnings: vec![],
    })
    .unwrap()
}
