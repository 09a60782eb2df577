//! Every config error path names the file, the key and what is allowed.
//!
//! Table-free by construction: each numeric leaf of a shipped config file is set to a value no
//! range allows and the error must name exactly that key; each table gets an unknown key and
//! loses each of its keys in turn. New config files join by adding one line to `FILES`.

use quadpilot::config::{self, ConfigError, Validate};
use serde::de::DeserializeOwned;
use std::path::Path;
use toml::Value;

fn parse<T: DeserializeOwned + Validate>(text: &str) -> Result<T, ConfigError> {
    config::parse::<T>(Path::new("config/under-test.toml"), text)
}

/// Dotted paths of every leaf (arrays of numbers give `key[i]`).
fn leaves(prefix: &str, v: &Value, out: &mut Vec<(String, Value)>) {
    match v {
        Value::Table(t) => {
            for (k, v) in t {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                leaves(&p, v, out);
            }
        }
        Value::Array(a) if a.iter().all(|x| x.is_float() || x.is_integer()) => {
            for (i, x) in a.iter().enumerate() {
                out.push((format!("{prefix}[{i}]"), x.clone()));
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
}

fn set(root: &mut Value, path: &str, new: Value) {
    let (path, index) = match path.find('[') {
        Some(i) => (
            &path[..i],
            Some(path[i + 1..path.len() - 1].parse::<usize>().unwrap()),
        ),
        None => (path, None),
    };
    let mut v = root;
    for part in path.split('.') {
        v = v.get_mut(part).unwrap();
    }
    match index {
        Some(i) => v.as_array_mut().unwrap()[i] = new,
        None => *v = new,
    }
}

fn remove(root: &mut Value, path: &str) {
    let (parent, key) = path.rsplit_once('.').unwrap_or(("", path));
    let mut v = root;
    if !parent.is_empty() {
        for part in parent.split('.') {
            v = v.get_mut(part).unwrap();
        }
    }
    v.as_table_mut().unwrap().remove(key);
}

/// Checks every error path of one config file type against its shipped file.
fn check_file<T: DeserializeOwned + Validate>(file: &str, skip_numeric: &[&str]) {
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join(file)).unwrap();
    parse::<T>(&text).unwrap_or_else(|e| panic!("shipped {file} must load: {e}"));
    let root: Value = toml::from_str(&text).unwrap();
    let mut all = Vec::new();
    leaves("", &root, &mut all);
    let mut numeric = 0;
    for (key, value) in &all {
        // A number no range allows.
        if (value.is_float() || value.is_integer()) && !skip_numeric.contains(&key.as_str()) {
            numeric += 1;
            let bad = if value.is_float() {
                Value::Float(-1e12)
            } else {
                Value::Integer(-1_000_000_000)
            };
            let mut v = root.clone();
            set(&mut v, key, bad);
            let e = parse::<T>(&toml::to_string(&v).unwrap())
                .err()
                .unwrap_or_else(|| panic!("{file}: {key} = -1e12 was accepted"));
            let shown = e.to_string();
            assert!(shown.contains("config/under-test.toml"), "{shown}");
            // integers that are unsigned in Rust fail in serde before the range check: then
            // the key's last part is named
            let last = key.rsplit('.').next().unwrap();
            let last = last.split('[').next().unwrap();
            assert!(
                e.key == *key || e.key.ends_with(last) || shown.contains(last),
                "{file}: {key} out of range gave an error naming {:?}: {shown}",
                e.key
            );
            assert!(
                shown.contains("allowed")
                    || shown.contains("invalid value")
                    || shown.contains("expected"),
                "{file}: {key}: error does not say what is allowed: {shown}"
            );
        }
        // Each key missing.
        let table_key = key.split('[').next().unwrap();
        let mut v = root.clone();
        remove(&mut v, table_key);
        let e = parse::<T>(&toml::to_string(&v).unwrap())
            .err()
            .unwrap_or_else(|| panic!("{file}: missing {table_key} was accepted"));
        let (table, last) = table_key.rsplit_once('.').unwrap_or(("", table_key));
        // serde reports a missing key at its table's span: the key is named with its table
        // when the table has a header in the file
        assert!(
            e.key == table_key || e.key == last || e.key == format!("{table}.{last}"),
            "{file}: missing {table_key}: {e}"
        );
        assert!(e.message.contains("missing"), "{e}");
    }
    assert!(numeric > 0, "{file} has no numbers to check?");
    // An unknown key in every table.
    let mut tables = vec![String::new()];
    for (key, _) in &all {
        let mut parts: Vec<&str> = key.split('.').collect();
        parts.pop();
        for n in 1..=parts.len() {
            let t = parts[..n].join(".");
            if !tables.contains(&t) {
                tables.push(t);
            }
        }
    }
    for t in tables {
        let mut v = root.clone();
        let mut tv = &mut v;
        if !t.is_empty() {
            for part in t.split('.') {
                tv = tv.get_mut(part).unwrap();
            }
        }
        if let Some(tab) = tv.as_table_mut() {
            tab.insert("no_such_key".into(), Value::Integer(1));
        } else {
            continue; // arrays of tables are checked through their element type
        }
        let e = parse::<T>(&toml::to_string(&v).unwrap())
            .err()
            .unwrap_or_else(|| panic!("{file}: unknown key in [{t}] accepted"));
        let want = if t.is_empty() {
            "no_such_key".to_string()
        } else {
            format!("{t}.no_such_key")
        };
        assert_eq!(e.key, want, "{e}");
        assert!(
            e.message.contains("unknown field") && e.message.contains("expected"),
            "{e}"
        );
    }
}

#[test]
fn quadrotor_toml_error_paths() {
    check_file::<quadpilot::physics::QuadrotorFile>("config/quadrotor.toml", &[]);
}

#[test]
fn inconsistent_vehicle_values_are_named() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/quadrotor.toml"
    ))
    .unwrap();
    let weak = text.replace("motor_thrust_max_n = 8.5", "motor_thrust_max_n = 1.0");
    let e = parse::<quadpilot::physics::QuadrotorFile>(&weak).unwrap_err();
    assert_eq!(e.key, "vehicle.motor_thrust_max_n");
    assert!(e.message.contains("cannot lift"), "{e}");
    let odd_rate = text.replace("control_rate_hz = 50.0", "control_rate_hz = 70.0");
    let e = parse::<quadpilot::physics::QuadrotorFile>(&odd_rate).unwrap_err();
    assert_eq!(e.key, "action.control_rate_hz");
    assert!(e.message.contains("allowed"), "{e}");
    let bad_type = text.replace("motor_lag = true", "motor_lag = \"yes\"");
    let e = parse::<quadpilot::physics::QuadrotorFile>(&bad_type).unwrap_err();
    assert!(e.to_string().contains("line"), "{e}");
}

#[test]
fn quadpilot_toml_error_paths() {
    check_file::<quadpilot::program::ProgramFile>("config/quadpilot.toml", &[]);
}

#[test]
fn tasks_toml_error_paths() {
    check_file::<quadpilot::tasks::config::TasksFile>("config/tasks.toml", &[]);
}

#[test]
fn classical_toml_error_paths() {
    check_file::<quadpilot::control::classical::ClassicalConfig>("config/classical.toml", &[]);
}

#[test]
fn track_files_error_paths() {
    for t in ["config/tracks/figure8.toml", "config/tracks/splits.toml"] {
        check_file::<quadpilot::tasks::track::TrackFile>(t, &[]);
    }
}
