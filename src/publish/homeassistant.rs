//! Home Assistant MQTT discovery (DESIGN.md §6, round 2): the retained
//! `<discovery_prefix>/sensor/<object_id>/config` documents that make the rig and its plots
//! appear as sensors in Home Assistant without any YAML, as Frigate or Zigbee2MQTT users expect.
//!
//! Built once from the config ([`Discovery::new`]): no new topic carries data, every sensor
//! reads a topic of the contract with a `value_template`:
//!
//! | object id                          | reads                    | value                          |
//! |------------------------------------|--------------------------|--------------------------------|
//! | `<rig>_status`                     | `status`                 | `online` / `stopped` / `offline` |
//! | `<rig>_phase`                      | `state`                  | `phase` (attributes: the state)  |
//! | `<rig>_progress`                   | `state`                  | `progress` in %                |
//! | `<rig>_<plot>_heads`               | `plot/<plot>/summary`    | `n_heads`                      |
//! | `<rig>_<plot>_row<r>_<trait>`      | `plot/<plot>/summary`    | the row's mean (attributes: sd, median, n) |
//!
//! for each configured plot, row and trait (`length_cm`, `width_cm`, `volume_cm3`). All
//! sensors belong to one device `wheat3dgs <rig>`. The [`client`](super::client) publishes the
//! documents (retained, QoS 1) after every connect and again whenever Home Assistant announces
//! itself on `<discovery_prefix>/status` with `online`. Ids may contain `.`, which discovery
//! object ids may not: it becomes `_`, and two ids that then collide are an error.

use std::collections::HashMap;

use serde_json::{json, Value};

use super::error::{PublishError, Result};
use super::topics::{check_id, Topics};

/// Home Assistant's default discovery prefix.
pub const DEFAULT_DISCOVERY_PREFIX: &str = "homeassistant";

/// The summary fields that become one sensor per row: (field, name, unit).
const TRAITS: [(&str, &str, &str); 3] =
    [("length_cm", "length", "cm"), ("width_cm", "width", "cm"), ("volume_cm3", "volume", "cm³")];

/// One retained discovery document.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DiscoveryEntry {
    /// `<discovery_prefix>/sensor/<object_id>/config`.
    pub topic: String,
    /// The JSON config document.
    pub payload: String,
}

/// A configured plot as discovery sees it: its id and its rows (index, genotype).
#[derive(Clone, Debug)]
pub struct DiscoveryPlot {
    pub id: String,
    pub rows: Vec<(u32, String)>,
}

/// Every discovery document of one rig and the topic on which Home Assistant announces itself.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Discovery {
    birth_topic: String,
    entries: Vec<DiscoveryEntry>,
}

/// Checks a discovery prefix: a plain topic (non-empty levels, no wildcards, no leading `$`).
pub fn check_discovery_prefix(prefix: &str) -> std::result::Result<(), String> {
    if prefix.is_empty() || prefix.split('/').any(str::is_empty) {
        return Err(format!("must be a topic without empty levels, found {prefix:?}"));
    }
    if prefix.starts_with('$') || prefix.contains(['+', '#', '\0']) {
        return Err(format!("must not contain wildcards or start with '$', found {prefix:?}"));
    }
    Ok(())
}

/// `id` as a discovery object id part (`[a-zA-Z0-9_-]`).
fn object_part(id: &str) -> String {
    id.replace('.', "_")
}

impl Discovery {
    /// The documents for rig `rig_id` (its topics `topics`) and `plots`, under
    /// `discovery_prefix`. Errors on a bad prefix or id, or on two ids that give one object id.
    pub fn new(
        discovery_prefix: &str,
        topics: &Topics,
        rig_id: &str,
        plots: &[DiscoveryPlot],
    ) -> Result<Self> {
        let bad = |reason: String| PublishError::BadOption { key: "homeassistant.discovery_prefix", reason };
        check_discovery_prefix(discovery_prefix).map_err(bad)?;
        check_id("rig id", rig_id)?;
        let rig = object_part(rig_id);
        let device = json!({
            "identifiers": [format!("wheat3dgs_{rig}")],
            "name": format!("wheat3dgs {rig_id}"),
            "manufacturer": "wheat3dgs",
            "model": "wheatd field phenotyping rig",
            "sw_version": env!("CARGO_PKG_VERSION"),
        });
        let origin = json!({ "name": "wheatd", "sw_version": env!("CARGO_PKG_VERSION") });
        let mut entries = Vec::new();
        let mut owners: HashMap<String, String> = HashMap::new();
        let mut add = |object_id: String, owner: String, mut doc: Value| -> Result<()> {
            if let Some(first) = owners.insert(object_id.clone(), owner.clone()) {
                return Err(PublishError::BadOption {
                    key: "homeassistant",
                    reason: format!("{first} and {owner} give the same discovery object id {object_id:?}"),
                });
            }
            doc["unique_id"] = json!(format!("wheat3dgs_{object_id}"));
            doc["object_id"] = json!(object_id);
            doc["device"] = device.clone();
            doc["origin"] = origin.clone();
            entries.push(DiscoveryEntry {
                topic: format!("{discovery_prefix}/sensor/{object_id}/config"),
                payload: doc.to_string(),
            });
            Ok(())
        };
        let status = topics.status();
        // The rig's state is only meaningful while the daemon is connected.
        let available = json!({
            "availability_topic": status,
            "availability_template": "{{ 'online' if value == 'online' else 'offline' }}",
        });
        add(
            format!("{rig}_status"),
            format!("rig {rig_id:?}"),
            json!({ "name": "Status", "state_topic": status, "icon": "mdi:lan-connect" }),
        )?;
        let mut phase = json!({
            "name": "Phase",
            "state_topic": topics.state(),
            "value_template": "{{ value_json.phase }}",
            "json_attributes_topic": topics.state(),
            "icon": "mdi:state-machine",
        });
        merge(&mut phase, &available);
        add(format!("{rig}_phase"), format!("rig {rig_id:?}"), phase)?;
        let mut progress = json!({
            "name": "Progress",
            "state_topic": topics.state(),
            "value_template": "{{ (value_json.progress * 100) | round(0) }}",
            "unit_of_measurement": "%",
            "state_class": "measurement",
        });
        merge(&mut progress, &available);
        add(format!("{rig}_progress"), format!("rig {rig_id:?}"), progress)?;

        for plot in plots {
            let summary = topics.summary(&plot.id)?;
            let p = object_part(&plot.id);
            add(
                format!("{rig}_{p}_heads"),
                format!("plot {:?}", plot.id),
                json!({
                    "name": format!("{} heads", plot.id),
                    "state_topic": summary,
                    "value_template": "{{ value_json.n_heads }}",
                    "state_class": "measurement",
                    "icon": "mdi:barley",
                    "json_attributes_topic": summary,
                    "json_attributes_template":
                        "{{ {'scan_id': value_json.scan_id, 'captured_at': value_json.captured_at, 'psnr': value_json.quality.psnr} | tojson }}",
                }),
            )?;
            for (row, genotype) in &plot.rows {
                // The row's entry of `rows[]`, or none when this summary lacks it.
                let pick = format!(
                    "{{% set r = value_json.rows | selectattr('row', 'eq', {row}) | first | default(none) %}}"
                );
                for (field, name, unit) in TRAITS {
                    add(
                        format!("{rig}_{p}_row{row}_{field}"),
                        format!("plot {:?} row {row}", plot.id),
                        json!({
                            "name": format!("{} row {row} {genotype} {name}", plot.id),
                            "state_topic": summary,
                            "value_template": format!(
                                "{pick}{{{{ r.{field}.mean if r is not none and r.{field}.mean is not none else none }}}}"
                            ),
                            "unit_of_measurement": unit,
                            "state_class": "measurement",
                            "suggested_display_precision": 2,
                            "json_attributes_topic": summary,
                            "json_attributes_template": format!(
                                "{pick}{{{{ ({{'genotype': r.genotype, 'n_heads': r.n_heads, 'sd': r.{field}.sd, 'median': r.{field}.median, 'scan_id': value_json.scan_id}} if r is not none else {{}}) | tojson }}}}"
                            ),
                        }),
                    )?;
                }
            }
        }
        Ok(Discovery { birth_topic: format!("{discovery_prefix}/status"), entries })
    }

    /// `<discovery_prefix>/status`, where Home Assistant publishes `online` when it starts.
    pub fn birth_topic(&self) -> &str {
        &self.birth_topic
    }

    /// The documents, rig sensors first, then per plot.
    pub fn entries(&self) -> &[DiscoveryEntry] {
        &self.entries
    }
}

fn merge(doc: &mut Value, extra: &Value) {
    if let (Some(d), Some(e)) = (doc.as_object_mut(), extra.as_object()) {
        for (k, v) in e {
            d.insert(k.clone(), v.clone());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plots() -> Vec<DiscoveryPlot> {
        vec![DiscoveryPlot { id: "plot_07".into(), rows: vec![(1, "CH Nara".into()), (2, "Arina".into())] }]
    }

    #[test]
    fn one_document_per_rig_sensor_plot_and_row_trait() {
        let t = Topics::new("wheat3dgs/<rig_id>", "fip-1").unwrap();
        let d = Discovery::new("homeassistant", &t, "fip-1", &plots()).unwrap();
        assert_eq!(d.birth_topic(), "homeassistant/status");
        let topics: Vec<&str> = d.entries().iter().map(|e| e.topic.as_str()).collect();
        assert_eq!(topics.len(), 3 + 1 + 2 * 3);
        assert_eq!(topics[0], "homeassistant/sensor/fip-1_status/config");
        assert!(topics.contains(&"homeassistant/sensor/fip-1_plot_07_row2_volume_cm3/config"));
        let doc: Value = serde_json::from_str(&d.entries()[9].payload).unwrap();
        assert_eq!(doc["state_topic"], "wheat3dgs/fip-1/plot/plot_07/summary");
        assert_eq!(doc["unit_of_measurement"], "cm³");
        assert_eq!(doc["name"], "plot_07 row 2 Arina volume");
        assert_eq!(doc["unique_id"], "wheat3dgs_fip-1_plot_07_row2_volume_cm3");
        assert_eq!(doc["device"]["identifiers"][0], "wheat3dgs_fip-1");
    }

    #[test]
    fn colliding_ids_and_bad_prefixes_are_errors() {
        let t = Topics::new("w/<rig_id>", "r1").unwrap();
        let two = vec![
            DiscoveryPlot { id: "a.b".into(), rows: vec![] },
            DiscoveryPlot { id: "a_b".into(), rows: vec![] },
        ];
        let e = Discovery::new("homeassistant", &t, "r1", &two).unwrap_err().to_string();
        assert!(e.contains("\"a.b\"") && e.contains("\"a_b\""), "{e}");
        for p in ["", "ha/", "/ha", "h+a", "ha/#", "$SYS"] {
            assert!(Discovery::new(p, &t, "r1", &[]).is_err(), "{p:?}");
            assert!(check_discovery_prefix(p).is_err(), "{p:?}");
        }
        assert!(check_discovery_prefix("site/ha").is_ok());
    }
}
