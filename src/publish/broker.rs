//! The broker URL of the `[mqtt]` config: `mqtt://host[:port]` (also `tcp://`), or
//! `mqtts://host[:port]` (also `ssl://`) when built with the `mqtt-tls` cargo feature.
//!
//! The host is a DNS name, an IPv4 address or a bracketed IPv6 address (`[::1]`); the port
//! defaults to 1883 (8883 for TLS). User info, paths other than `/`, queries and fragments are
//! rejected rather than ignored, so a URL never means something other than what it says.

use std::fmt;
use std::str::FromStr;

use super::error::{PublishError, Result};

/// A parsed broker address.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BrokerUrl {
    /// Host as given; IPv6 addresses keep their brackets (`[::1]`), as socket addresses need.
    pub host: String,
    pub port: u16,
    /// `mqtts://` / `ssl://`.
    pub tls: bool,
}

impl BrokerUrl {
    /// Parses `url`; the error is one line naming the URL and what is wrong with it.
    pub fn parse(url: &str) -> Result<BrokerUrl> {
        let bad = |reason: &str| PublishError::bad_url(url, reason);
        let (scheme, rest) = url
            .split_once("://")
            .ok_or_else(|| bad("expected mqtt://host[:port] (or mqtts://host[:port])"))?;
        let tls = match scheme.to_ascii_lowercase().as_str() {
            "mqtt" | "tcp" => false,
            "mqtts" | "ssl" => true,
            _ => return Err(bad(&format!("unknown scheme {scheme:?}, expected mqtt:// or mqtts://"))),
        };
        if tls && !cfg!(feature = "mqtt-tls") {
            return Err(bad("TLS (mqtts://) needs wheatd built with the cargo feature `mqtt-tls`"));
        }
        let authority = rest.strip_suffix('/').unwrap_or(rest);
        if authority.contains('@') {
            return Err(bad(
                "user info (user:password@) is not supported: set mqtt.username and mqtt.password_file",
            ));
        }
        if let Some(c) = authority.chars().find(|c| matches!(c, '/' | '?' | '#')) {
            return Err(bad(&format!("unexpected {c:?}: only host and port may follow the scheme")));
        }
        let (host, port) = if let Some(v6) = authority.strip_prefix('[') {
            let (addr, after) = v6.split_once(']').ok_or_else(|| bad("unclosed '[' in IPv6 host"))?;
            if addr.parse::<std::net::Ipv6Addr>().is_err() {
                return Err(bad(&format!("{addr:?} is not an IPv6 address")));
            }
            let port = match after {
                "" => None,
                p => Some(p.strip_prefix(':').ok_or_else(|| bad("expected ':' after ']'"))?),
            };
            (format!("[{addr}]"), port)
        } else {
            let mut parts = authority.splitn(2, ':');
            let host = parts.next().unwrap_or_default();
            let port = parts.next();
            if port.is_some_and(|p| p.contains(':')) {
                return Err(bad("IPv6 hosts must be in brackets, e.g. mqtt://[::1]:1883"));
            }
            if host.is_empty() {
                return Err(bad("missing host"));
            }
            if let Some(c) =
                host.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_')))
            {
                return Err(bad(&format!("unexpected {c:?} in host {host:?}")));
            }
            (host.to_string(), port)
        };
        let port = match port {
            None => {
                if tls {
                    8883
                } else {
                    1883
                }
            }
            Some(p) => match p.parse::<u16>() {
                Ok(0) | Err(_) => return Err(bad(&format!("port must be 1..65535, found {p:?}"))),
                Ok(n) => n,
            },
        };
        Ok(BrokerUrl { host, port, tls })
    }
}

impl FromStr for BrokerUrl {
    type Err = PublishError;
    fn from_str(s: &str) -> Result<Self> {
        BrokerUrl::parse(s)
    }
}

/// `url` with any user info (`user:password@`) replaced by `***@`, so that a URL can be shown
/// in an error or a log without the credentials in it.
pub fn redact_userinfo(url: &str) -> String {
    let start = url.find("://").map_or(0, |i| i + 3);
    let end = url[start..].find(['/', '?', '#']).map_or(url.len(), |i| start + i);
    match url[start..end].rfind('@') {
        Some(at) => format!("{}***{}", &url[..start], &url[start + at..]),
        None => url.to_string(),
    }
}

impl fmt::Display for BrokerUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}://{}:{}", if self.tls { "mqtts" } else { "mqtt" }, self.host, self.port)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ok(url: &str) -> BrokerUrl {
        BrokerUrl::parse(url).unwrap_or_else(|e| panic!("{url}: {e}"))
    }

    #[test]
    fn good_urls() {
        for (url, host, port) in [
            ("mqtt://127.0.0.1:1883", "127.0.0.1", 1883),
            ("mqtt://broker.local", "broker.local", 1883),
            ("tcp://b-1_x:18830/", "b-1_x", 18830),
            ("MQTT://h:1", "h", 1),
            ("mqtt://[::1]:2883", "[::1]", 2883),
            ("mqtt://[fe80::1]", "[fe80::1]", 1883),
        ] {
            assert_eq!(ok(url), BrokerUrl { host: host.into(), port, tls: false }, "{url}");
        }
        assert_eq!(ok("mqtt://h:1883").to_string(), "mqtt://h:1883");
    }

    #[test]
    fn bad_urls_are_one_line_naming_the_url() {
        for (url, needle) in [
            ("127.0.0.1:1883", "expected mqtt://"),
            ("http://h:80", "unknown scheme \"http\""),
            ("mqtt://", "missing host"),
            ("mqtt://:1883", "missing host"),
            ("mqtt://h:0", "port must be 1..65535"),
            ("mqtt://h:70000", "port must be 1..65535"),
            ("mqtt://h:x", "port must be 1..65535"),
            ("mqtt://u:p@h", "mqtt.password_file"),
            ("mqtt://h/path", "unexpected '/'"),
            ("mqtt://h?client_id=1", "unexpected '?'"),
            ("mqtt://::1:1883", "IPv6 hosts must be in brackets"),
            ("mqtt://[::1", "unclosed"),
            ("mqtt://[zz]:1", "not an IPv6 address"),
            ("mqtt://h o", "unexpected ' '"),
        ] {
            let e = BrokerUrl::parse(url).unwrap_err().to_string();
            let shown = redact_userinfo(url);
            assert!(e.starts_with(&format!("invalid MQTT broker URL {shown:?}: ")), "{url}: {e}");
            assert!(e.contains(needle), "{url}: {e}");
            assert!(!e.contains('\n'));
        }
    }

    #[test]
    fn a_password_in_the_url_never_appears_in_the_error() {
        for url in [
            "mqtt://rig:s3cret@h:1883",
            "mqtts://rig:s3cret@h",
            "mqtt://rig:s3cret@",
            "rig:s3cret@h",
            "x://a:s3cret@b/c",
        ] {
            let e = BrokerUrl::parse(url).unwrap_err().to_string();
            assert!(!e.contains("s3cret") && !e.contains("rig:"), "{url}: {e}");
        }
        assert_eq!(redact_userinfo("mqtt://u:p@h:1/x@y"), "mqtt://***@h:1/x@y");
        assert_eq!(redact_userinfo("mqtt://h:1"), "mqtt://h:1");
    }

    #[cfg(not(feature = "mqtt-tls"))]
    #[test]
    fn tls_without_the_feature_says_which_feature() {
        let e = BrokerUrl::parse("mqtts://h").unwrap_err().to_string();
        assert!(e.contains("mqtt-tls"), "{e}");
    }

    #[cfg(feature = "mqtt-tls")]
    #[test]
    fn tls_default_port() {
        assert_eq!(ok("mqtts://h"), BrokerUrl { host: "h".into(), port: 8883, tls: true });
        assert_eq!(ok("ssl://h:1"), BrokerUrl { host: "h".into(), port: 1, tls: true });
    }
}
