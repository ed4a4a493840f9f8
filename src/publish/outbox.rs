//! The persistent outbox: plot summaries waiting for the broker's PUBACK (SQLite in WAL mode,
//! `synchronous = FULL`, so a row is on disk once [`Outbox::enqueue`] returns).
//!
//! Life of a row: the daemon's summary is inserted *before* it is published; the publisher
//! sends every row on each (re)connect and deletes it only when the broker acknowledges it.
//! A crash, a broker outage or a lost PUBACK therefore means the summary is sent again
//! (at-least-once); consumers de-duplicate on `msg_id`.
//!
//! `msg_id` is unique: enqueueing a summary whose `msg_id` is already waiting (the same scan
//! processed again) replaces its payload and bumps its `revision`; a PUBACK for the older
//! revision does not delete the newer one, which is then sent in turn.
//!
//! Size policy: everything is kept until acknowledged, with no cap and no expiry. A summary is
//! a few kB (the test `summary_payload_size` measures about 1.0 kB for 3 rows and 4.8 kB for
//! 20 rows), so even 100 plots of 20 rows a night for a year without a broker stay under 200 MB.
//! Dropping data silently would be worse than using that disk; the backlog is visible as
//! `outbox_len` on `stats` and in [`Link`](super::Link). Payloads over [`MAX_PAYLOAD_BYTES`]
//! are refused at enqueue time so that one row can never block the queue.
//!
//! Several connections may use the file at once (WAL, 5 s busy timeout), e.g. the daemon's
//! publisher and a one-shot `wheatd scan` that only enqueues.

use std::path::{Path, PathBuf};

use rusqlite::{params, Connection, OptionalExtension};

use super::error::{PublishError, Result};
use super::payload::{now_utc, PlotSummary};
use super::topics::Topics;

/// Largest payload the outbox accepts, bytes (the client's MQTT packet limit is above it).
pub const MAX_PAYLOAD_BYTES: usize = 256 * 1024;

/// Schema version stored in `PRAGMA user_version`.
const SCHEMA_VERSION: i64 = 1;

const CREATE: &str = "
CREATE TABLE IF NOT EXISTS outbox (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    msg_id TEXT NOT NULL UNIQUE,
    topic TEXT NOT NULL,
    payload BLOB NOT NULL,
    retain INTEGER NOT NULL CHECK (retain IN (0, 1)),
    revision INTEGER NOT NULL DEFAULT 1,
    attempts INTEGER NOT NULL DEFAULT 0,
    enqueued_at TEXT NOT NULL,
    last_attempt_at TEXT
);";

/// One waiting message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OutboxEntry {
    /// Row id; rows are sent in id order (oldest first).
    pub id: i64,
    /// Bumped when the payload of the same `msg_id` is replaced.
    pub revision: i64,
    pub msg_id: String,
    pub topic: String,
    pub payload: Vec<u8>,
    pub retain: bool,
    /// How many times it has been handed to the MQTT client.
    pub attempts: u32,
    /// RFC 3339 UTC.
    pub enqueued_at: String,
}

/// One message to store ([`Outbox::enqueue_all`]).
#[derive(Clone, Copy, Debug)]
pub struct Message<'a> {
    pub msg_id: &'a str,
    pub topic: &'a str,
    pub payload: &'a [u8],
    pub retain: bool,
}

/// The outbox database.
pub struct Outbox {
    conn: Connection,
    path: PathBuf,
}

impl std::fmt::Debug for Outbox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outbox").field("path", &self.path).finish()
    }
}

fn rfc3339_now() -> String {
    now_utc().format(&time::format_description::well_known::Rfc3339).unwrap_or_default()
}

impl Outbox {
    /// Opens (creating it and its folder if needed) the outbox at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Outbox> {
        let path = path.as_ref().to_path_buf();
        let conn =
            crate::sqlite::open_versioned(&path, CREATE, SCHEMA_VERSION, "outbox", "an outbox database")
                .map_err(|msg| PublishError::outbox(&path, msg))?;
        Ok(Outbox { conn, path })
    }

    /// The database file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn err(&self, op: &str, e: rusqlite::Error) -> PublishError {
        PublishError::outbox(&self.path, format!("{op}: {e}"))
    }

    /// Stores a message durably and returns its row id. A message with the same `msg_id`
    /// already waiting is replaced (same row id, next revision).
    pub fn enqueue(&mut self, msg_id: &str, topic: &str, payload: &[u8], retain: bool) -> Result<i64> {
        Ok(self.enqueue_all(&[Message { msg_id, topic, payload, retain }])?[0])
    }

    /// Stores several messages in one transaction: after a crash either all of them are
    /// waiting or none is (a summary and the `scan_finished` event of the same scan).
    pub fn enqueue_all(&mut self, messages: &[Message<'_>]) -> Result<Vec<i64>> {
        for m in messages {
            if m.payload.len() > MAX_PAYLOAD_BYTES {
                return Err(PublishError::outbox(
                    &self.path,
                    format!(
                        "payload of {:?} is {} bytes, at most {MAX_PAYLOAD_BYTES} allowed",
                        m.msg_id,
                        m.payload.len()
                    ),
                ));
            }
        }
        let tx = self
            .conn
            .transaction()
            .map_err(|e| PublishError::outbox(&self.path, format!("cannot begin: {e}")))?;
        let mut ids = Vec::with_capacity(messages.len());
        for m in messages {
            let id = tx
                .query_row(
                    "INSERT INTO outbox (msg_id, topic, payload, retain, enqueued_at) VALUES (?1, ?2, ?3, ?4, ?5)
                     ON CONFLICT (msg_id) DO UPDATE SET topic = excluded.topic, payload = excluded.payload,
                         retain = excluded.retain, enqueued_at = excluded.enqueued_at, revision = revision + 1
                     RETURNING id",
                    params![m.msg_id, m.topic, m.payload, m.retain, rfc3339_now()],
                    |r| r.get(0),
                )
                .map_err(|e| PublishError::outbox(&self.path, format!("cannot insert: {e}")))?;
            ids.push(id);
        }
        tx.commit().map_err(|e| PublishError::outbox(&self.path, format!("cannot commit: {e}")))?;
        Ok(ids)
    }

    /// Stores a plot summary for its retained `plot/<plot_id>/summary` topic.
    pub fn enqueue_summary(&mut self, topics: &Topics, summary: &PlotSummary) -> Result<i64> {
        let topic = topics.summary(&summary.plot_id)?;
        self.enqueue(&summary.msg_id, &topic, &summary.to_json(), true)
    }

    fn entry(r: &rusqlite::Row<'_>) -> rusqlite::Result<OutboxEntry> {
        Ok(OutboxEntry {
            id: r.get(0)?,
            revision: r.get(1)?,
            msg_id: r.get(2)?,
            topic: r.get(3)?,
            payload: r.get(4)?,
            retain: r.get(5)?,
            attempts: r.get(6)?,
            enqueued_at: r.get(7)?,
        })
    }

    /// The oldest `limit` waiting messages, oldest first.
    pub fn pending(&self, limit: usize) -> Result<Vec<OutboxEntry>> {
        let limit = i64::try_from(limit).unwrap_or(i64::MAX);
        let mut st = self
            .conn
            .prepare_cached(
                "SELECT id, revision, msg_id, topic, payload, retain, attempts, enqueued_at
                 FROM outbox ORDER BY id LIMIT ?1",
            )
            .map_err(|e| self.err("cannot read", e))?;
        let rows = st.query_map([limit], Self::entry).map_err(|e| self.err("cannot read", e))?;
        rows.collect::<rusqlite::Result<Vec<_>>>().map_err(|e| self.err("cannot read", e))
    }

    /// The waiting message with row id `id`.
    pub fn get(&self, id: i64) -> Result<Option<OutboxEntry>> {
        self.conn
            .query_row(
                "SELECT id, revision, msg_id, topic, payload, retain, attempts, enqueued_at
                 FROM outbox WHERE id = ?1",
                [id],
                Self::entry,
            )
            .optional()
            .map_err(|e| self.err("cannot read", e))
    }

    /// Counts one more hand-over to the MQTT client.
    pub fn mark_attempt(&self, id: i64) -> Result<()> {
        self.conn
            .execute(
                "UPDATE outbox SET attempts = attempts + 1, last_attempt_at = ?2 WHERE id = ?1",
                params![id, rfc3339_now()],
            )
            .map_err(|e| self.err("cannot update", e))?;
        Ok(())
    }

    /// The broker acknowledged revision `revision` of row `id`: deletes it unless it has been
    /// replaced by a newer revision since. Returns whether a row was deleted.
    pub fn acknowledge(&self, id: i64, revision: i64) -> Result<bool> {
        let n = self
            .conn
            .execute("DELETE FROM outbox WHERE id = ?1 AND revision = ?2", [id, revision])
            .map_err(|e| self.err("cannot delete", e))?;
        Ok(n > 0)
    }

    /// Number of waiting messages.
    pub fn len(&self) -> Result<usize> {
        let n: i64 = self
            .conn
            .query_row("SELECT count(*) FROM outbox", [], |r| r.get(0))
            .map_err(|e| self.err("cannot count", e))?;
        Ok(usize::try_from(n).unwrap_or(0))
    }

    /// Whether nothing is waiting.
    pub fn is_empty(&self) -> Result<bool> {
        Ok(self.len()? == 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_survive_reopening_in_order() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state/outbox.sqlite");
        {
            let mut o = Outbox::open(&path).unwrap();
            assert!(o.is_empty().unwrap());
            assert_eq!(o.enqueue("a", "t/a", b"A", true).unwrap(), 1);
            assert_eq!(o.enqueue("b", "t/b", b"B", false).unwrap(), 2);
            o.mark_attempt(1).unwrap();
        }
        let o = Outbox::open(&path).unwrap();
        let p = o.pending(10).unwrap();
        assert_eq!(p.iter().map(|e| e.msg_id.as_str()).collect::<Vec<_>>(), ["a", "b"]);
        assert_eq!(
            (p[0].payload.as_slice(), p[0].retain, p[0].attempts, p[0].revision),
            (&b"A"[..], true, 1, 1)
        );
        assert_eq!((p[1].topic.as_str(), p[1].retain, p[1].attempts), ("t/b", false, 0));
        assert!(p[0].enqueued_at.ends_with('Z'), "{}", p[0].enqueued_at);
        assert_eq!(o.pending(1).unwrap().len(), 1);
        let mode: String = o.conn.pragma_query_value(None, "journal_mode", |r| r.get(0)).unwrap();
        assert_eq!(mode, "wal");
    }

    #[test]
    fn acknowledge_deletes_only_the_sent_revision() {
        let dir = tempfile::tempdir().unwrap();
        let mut o = Outbox::open(dir.path().join("o.db")).unwrap();
        let id = o.enqueue("m", "t", b"v1", true).unwrap();
        // The same msg_id again (scan processed again) replaces the payload in place.
        assert_eq!(o.enqueue("m", "t", b"v2", true).unwrap(), id);
        let e = o.get(id).unwrap().unwrap();
        assert_eq!((e.revision, e.payload.as_slice()), (2, &b"v2"[..]));
        assert_eq!(o.len().unwrap(), 1);
        assert!(!o.acknowledge(id, 1).unwrap(), "an ack of revision 1 must not drop revision 2");
        assert!(o.acknowledge(id, 2).unwrap());
        assert!(o.is_empty().unwrap());
        assert!(o.get(id).unwrap().is_none());
        // Ids are never reused (AUTOINCREMENT), so a late ack cannot hit a newer row.
        assert!(o.enqueue("n", "t", b"x", true).unwrap() > id);
    }

    #[test]
    fn oversized_payload_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut o = Outbox::open(dir.path().join("o.db")).unwrap();
        let e = o.enqueue("big", "t", &vec![b'x'; MAX_PAYLOAD_BYTES + 1], true).unwrap_err().to_string();
        assert!(e.contains("at most 262144"), "{e}");
        assert!(o.is_empty().unwrap());
    }

    /// Guards issue 17: a summary and its `scan_finished` are stored together or not at all.
    #[test]
    fn enqueue_all_stores_every_message_or_none() {
        let dir = tempfile::tempdir().unwrap();
        let mut o = Outbox::open(dir.path().join("o.db")).unwrap();
        // A fault injected inside the transaction, at the second row.
        o.conn
            .execute_batch(
                "CREATE TEMP TRIGGER fail_b BEFORE INSERT ON outbox WHEN NEW.msg_id = 'b'
                 BEGIN SELECT RAISE(ABORT, 'injected'); END;",
            )
            .unwrap();
        let msg = |id| Message { msg_id: id, topic: "t", payload: b"x", retain: false };
        let e = o.enqueue_all(&[msg("a"), msg("b")]).unwrap_err().to_string();
        assert!(e.contains("injected"), "{e}");
        assert!(o.is_empty().unwrap(), "the first row was rolled back");
        o.conn.execute_batch("DROP TRIGGER fail_b").unwrap();
        let ids = o.enqueue_all(&[msg("a"), msg("b")]).unwrap();
        assert_eq!(ids.len(), 2);
        assert_eq!(o.len().unwrap(), 2);
    }

    #[test]
    fn not_a_database_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("outbox.sqlite");
        std::fs::write(&path, "this is not SQLite, just text that is long enough to have a header").unwrap();
        let e = Outbox::open(&path).unwrap_err().to_string();
        assert!(e.starts_with(&format!("outbox {}: ", path.display())), "{e}");
        assert!(e.contains("not a database"), "{e}");
    }

    #[test]
    fn newer_schema_version_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("o.db");
        Connection::open(&path).unwrap().pragma_update(None, "user_version", 7).unwrap();
        let e = Outbox::open(&path).unwrap_err().to_string();
        assert!(e.contains("schema version 7"), "{e}");
    }
}
