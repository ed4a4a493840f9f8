//! The daemon's SQLite files (its state, the MQTT outbox), opened one way: the folder created,
//! WAL journal, `synchronous = FULL` (a committed row survives power loss), a 5 s busy timeout, the
//! schema created on first open under `PRAGMA user_version`, a file of another version refused,
//! and the file checked to hold the expected table. Callers wrap the one-line message in their
//! own error type, which names the file.

use std::path::Path;
use std::time::Duration;

use rusqlite::Connection;

/// Opens (creating if needed) the database at `path` whose schema `create_sql` has version
/// `version` and contains `table`; `kind` says what the file is for errors ("an outbox database").
pub fn open_versioned(
    path: &Path,
    create_sql: &str,
    version: i64,
    table: &str,
    kind: &str,
) -> Result<Connection, String> {
    let err = |op: &str, e: &dyn std::fmt::Display| format!("{op}: {e}");
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err("cannot create its folder", &e))?;
    }
    let conn = Connection::open(path).map_err(|e| err("cannot open", &e))?;
    conn.busy_timeout(Duration::from_secs(5)).map_err(|e| err("cannot set busy timeout", &e))?;
    let mode: String = conn
        .pragma_update_and_check(None, "journal_mode", "WAL", |r| r.get(0))
        .map_err(|e| err("cannot open as SQLite database", &e))?;
    if !mode.eq_ignore_ascii_case("wal") {
        return Err(err("cannot enable WAL journal mode, got", &mode));
    }
    conn.pragma_update(None, "synchronous", "FULL").map_err(|e| err("cannot set synchronous", &e))?;
    let found: i64 =
        conn.pragma_query_value(None, "user_version", |r| r.get(0)).map_err(|e| err("cannot read", &e))?;
    match found {
        0 => conn
            .execute_batch(&format!("BEGIN; {create_sql} PRAGMA user_version = {version}; COMMIT;"))
            .map_err(|e| err("cannot create tables", &e))?,
        v if v == version => {}
        v => return Err(format!("schema version {v}, this build reads version {version}")),
    }
    // A file of the right version written by someone else must still have the table.
    conn.query_row(&format!("SELECT count(*) FROM {table}"), [], |r| r.get::<_, i64>(0))
        .map_err(|e| err(&format!("not {kind}"), &e))?;
    Ok(conn)
}

#[cfg(test)]
mod tests {
    use super::*;

    const CREATE: &str = "CREATE TABLE t (id INTEGER PRIMARY KEY);";

    #[test]
    fn creates_then_reopens_and_refuses_other_versions_and_foreign_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub/db.sqlite");
        let c = open_versioned(&path, CREATE, 3, "t", "a test database").unwrap();
        let mode: String = c.pragma_query_value(None, "journal_mode", |r| r.get(0)).unwrap();
        assert_eq!(mode, "wal");
        drop(c);
        assert!(open_versioned(&path, CREATE, 3, "t", "a test database").is_ok());
        let e = open_versioned(&path, CREATE, 4, "t", "a test database").unwrap_err();
        assert_eq!(e, "schema version 3, this build reads version 4");
        let e = open_versioned(&path, CREATE, 3, "other", "a test database").unwrap_err();
        assert!(e.starts_with("not a test database: "), "{e}");
        let junk = dir.path().join("junk");
        std::fs::write(&junk, vec![7u8; 4096]).unwrap();
        let e = open_versioned(&junk, CREATE, 3, "t", "a test database").unwrap_err();
        assert!(e.starts_with("cannot open as SQLite database: "), "{e}");
        assert_eq!(std::fs::read(&junk).unwrap(), vec![7u8; 4096], "a foreign file is left as it was");
    }
}
