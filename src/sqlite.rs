//! The daemon's SQLite files (its state, the MQTT outbox), opened one way: the folder created,
//! WAL journal, `synchronous = FULL` (a committed row survives power loss), a 5 s busy timeout, the
//! schema created on first open under `PRAGMA user_version`, a file of an older version migrated
//! forward in one transaction, a newer one refused, and the file checked to hold the expected
//! table. Callers wrap the one-line message in their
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
    open_with(path, create_sql, version, &[], table, kind)
}

/// [`open_versioned`] for a schema with a history: `create_sql` is the current schema, version
/// `migrations.len() + 1`; `migrations[i]` takes a file of version `i + 1` to `i + 2`. An older
/// file is brought to the current version in one transaction (all steps or none).
pub fn open_migrated(
    path: &Path,
    create_sql: &str,
    migrations: &[&str],
    table: &str,
    kind: &str,
) -> Result<Connection, String> {
    open_with(path, create_sql, migrations.len() as i64 + 1, migrations, table, kind)
}

/// Opens at `version`; `migrations` are the steps to it from version
/// `version - migrations.len()`.
fn open_with(
    path: &Path,
    create_sql: &str,
    version: i64,
    migrations: &[&str],
    table: &str,
    kind: &str,
) -> Result<Connection, String> {
    let oldest = version - migrations.len() as i64;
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
        v if (oldest..version).contains(&v) && v >= 1 => {
            let steps = migrations[(v - oldest) as usize..].join("\n");
            conn.execute_batch(&format!("BEGIN; {steps} PRAGMA user_version = {version}; COMMIT;")).map_err(
                |e| {
                    let _ = conn.execute_batch("ROLLBACK;");
                    err(&format!("cannot migrate from schema version {v} to {version}"), &e)
                },
            )?;
        }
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

    #[test]
    fn older_file_is_migrated_forward_in_one_transaction() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("db.sqlite");
        let c = open_migrated(&path, CREATE, &[], "t", "a test database").unwrap();
        c.execute("INSERT INTO t (id) VALUES (7)", []).unwrap();
        drop(c);
        // A failing second step leaves the file at version 1, its row kept.
        let bad = ["ALTER TABLE t ADD COLUMN a TEXT;", "ALTER TABLE nope ADD COLUMN b TEXT;"];
        let e = open_migrated(&path, CREATE, &bad, "t", "a test database").unwrap_err();
        assert!(e.starts_with("cannot migrate from schema version 1 to 3: "), "{e}");
        let c = open_migrated(&path, CREATE, &[], "t", "a test database").unwrap();
        let cols: i64 = c.query_row("SELECT count(*) FROM pragma_table_info('t')", [], |r| r.get(0)).unwrap();
        assert_eq!(cols, 1, "the first step was rolled back too");
        drop(c);
        let good = ["ALTER TABLE t ADD COLUMN a TEXT;", "ALTER TABLE t ADD COLUMN b TEXT;"];
        let c = open_migrated(&path, CREATE, &good, "t", "a test database").unwrap();
        let v: i64 = c.pragma_query_value(None, "user_version", |r| r.get(0)).unwrap();
        assert_eq!(v, 3);
        let (id, a): (i64, Option<String>) =
            c.query_row("SELECT id, a FROM t", [], |r| Ok((r.get(0)?, r.get(1)?))).unwrap();
        assert_eq!((id, a), (7, None));
    }
}
