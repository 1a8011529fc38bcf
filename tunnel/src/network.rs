//! The Zenoh session's configuration: the flags, on top of a Zenoh file if one is given.
//!
//! Robots share networks with other robots, so the defaults reach no one: nothing listens
//! unless `--listen` names an endpoint, the session connects only to the `--connect` endpoints,
//! and multicast scouting (Zenoh's default, which finds and joins every peer on the segment) is
//! off unless `--multicast-scouting`. Endpoints belong to the flags alone; a file carries the
//! rest (TLS and mTLS, access control, timeouts) and is refused if it names endpoints, so what
//! a command line shows is what listens.

use std::path::PathBuf;

use crate::TunnelError;

/// Where the session listens and what it connects to.
#[derive(Debug, Clone, Default)]
pub struct Network {
    /// Zenoh endpoints to listen on (`tcp/10.0.0.1:7447`, `tls/host:7448`); none by default.
    pub listen: Vec<String>,
    /// Zenoh endpoints to connect to; retried in the background until they answer.
    pub connect: Vec<String>,
    /// A Zenoh JSON5 configuration file for everything but the endpoints and scouting.
    pub zenoh_config: Option<PathBuf>,
    /// Find peers by UDP multicast on the local segment.
    pub multicast_scouting: bool,
}

impl Network {
    /// The session's configuration.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, TunnelError> {
        let mut config = self.base()?;
        set_endpoints(&mut config, "listen", "listen/endpoints", &self.listen)?;
        set_endpoints(&mut config, "connect", "connect/endpoints", &self.connect)?;
        set(
            &mut config,
            "scouting/multicast/enabled",
            if self.multicast_scouting {
                "true"
            } else {
                "false"
            },
        )?;
        // Zenoh's own shared memory would bypass the hosts' separation where "hosts" share a
        // machine (containers, network namespaces); the tunnel's frames go through the link.
        set(&mut config, "transport/shared_memory/enabled", "false")?;
        Ok(config)
    }

    /// Zenoh's defaults, or the file's settings once it is shown to name no endpoints.
    fn base(&self) -> Result<zenoh::Config, TunnelError> {
        let Some(path) = &self.zenoh_config else {
            return Ok(zenoh::Config::default());
        };
        let shown = path.display().to_string();
        let config = zenoh::Config::from_file(path).map_err(|e| TunnelError::ZenohConfigFile {
            path: shown.clone(),
            cause: e.to_string(),
        })?;
        let default = zenoh::Config::default();
        for (key, what) in [
            ("listen/endpoints", "listen endpoints"),
            ("connect/endpoints", "connect endpoints"),
        ] {
            if config.get_json(key).ok() != default.get_json(key).ok() {
                return Err(TunnelError::EndpointsInFile { path: shown, what });
            }
        }
        Ok(config)
    }
}

/// Sets `key` to exactly `endpoints`, each checked by Zenoh's own parser so a bad one is named
/// with its flag.
fn set_endpoints(
    config: &mut zenoh::Config,
    flag: &'static str,
    key: &'static str,
    endpoints: &[String],
) -> Result<(), TunnelError> {
    for e in endpoints {
        e.parse::<zenoh::config::EndPoint>()
            .map_err(|cause| TunnelError::Endpoint {
                flag,
                value: e.clone(),
                cause: cause.to_string(),
            })?;
    }
    let list = json_list(endpoints);
    set(config, key, &list)
}

fn set(config: &mut zenoh::Config, key: &'static str, json5: &str) -> Result<(), TunnelError> {
    config
        .insert_json5(key, json5)
        .map_err(|e| TunnelError::ZenohSetting {
            key,
            cause: e.to_string(),
        })
}

/// `["a", "b"]`, each endpoint quoted as JSON (an endpoint holds no control characters once
/// Zenoh has parsed it, but quotes and backslashes are escaped all the same).
fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items
        .iter()
        .map(|s| format!("\"{}\"", s.replace('\\', "\\\\").replace('"', "\\\"")))
        .collect();
    format!("[{}]", quoted.join(","))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn json(c: &zenoh::Config, key: &str) -> String {
        c.get_json(key).unwrap()
    }

    #[test]
    fn by_default_nothing_listens_and_no_one_is_scouted() {
        let c = Network::default().zenoh_config().unwrap();
        assert_eq!(json(&c, "listen/endpoints"), "[]");
        assert_eq!(json(&c, "connect/endpoints"), "[]");
        assert_eq!(json(&c, "scouting/multicast/enabled"), "false");
    }

    #[test]
    fn flags_set_the_endpoints() {
        let n = Network {
            listen: vec!["tcp/10.1.0.1:7447".into()],
            connect: vec!["tcp/10.1.0.2:7447".into(), "tls/robot:7448".into()],
            multicast_scouting: true,
            ..Network::default()
        };
        let c = n.zenoh_config().unwrap();
        assert_eq!(json(&c, "listen/endpoints"), r#"["tcp/10.1.0.1:7447"]"#);
        assert_eq!(
            json(&c, "connect/endpoints"),
            r#"["tcp/10.1.0.2:7447","tls/robot:7448"]"#
        );
        assert_eq!(json(&c, "scouting/multicast/enabled"), "true");
    }

    #[test]
    fn a_bad_endpoint_is_named_with_its_flag() {
        let n = Network {
            connect: vec!["10.1.0.2:7447".into()],
            ..Network::default()
        };
        let e = n.zenoh_config().unwrap_err().to_string();
        assert!(e.starts_with("--connect \"10.1.0.2:7447\""), "{e}");
    }

    #[test]
    fn a_file_with_endpoints_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("z.json5");
        std::fs::write(&p, r#"{ listen: { endpoints: ["tcp/0.0.0.0:7447"] } }"#).unwrap();
        let n = Network {
            zenoh_config: Some(p),
            ..Network::default()
        };
        let e = n.zenoh_config().unwrap_err().to_string();
        assert!(e.contains("listen endpoints are set with --listen"), "{e}");
    }

    #[test]
    fn a_file_keeps_its_other_settings_and_a_broken_one_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("z.json5");
        std::fs::write(
            &p,
            r#"{ transport: { link: { tls: { enable_mtls: true } } } }"#,
        )
        .unwrap();
        let n = Network {
            zenoh_config: Some(p.clone()),
            ..Network::default()
        };
        let c = n.zenoh_config().unwrap();
        assert_eq!(json(&c, "transport/link/tls/enable_mtls"), "true");
        assert_eq!(json(&c, "listen/endpoints"), "[]");

        std::fs::write(&p, "{ transport: ").unwrap();
        let e = n.zenoh_config().unwrap_err().to_string();
        assert!(
            e.starts_with(&format!("--zenoh-config {}:", p.display())),
            "{e}"
        );
    }
}
