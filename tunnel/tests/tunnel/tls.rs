//! The restricted configuration docs/across-hosts.md recommends: Zenoh over TLS with mutual
//! authentication, certificates generated here by openssl. A host whose certificate the CA
//! signed gets every verdict; one with a certificate of another CA, and one speaking plain TCP
//! to the TLS port, get none.

use crate::common;
use std::time::Duration;

use std::path::Path;
use std::process::Command;

use common::{batches, counted_losses, detector, missing, model, through, Net};

fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .output()
        .expect("openssl (Debian's openssl package) runs");
    assert!(out.status.success(), "openssl {args:?}: {out:?}");
}

/// A CA `ca` and, signed by it, a certificate `name` (with `san`, e.g. `IP:10.77.0.1`).
fn ca(dir: &Path, ca: &str) {
    #[rustfmt::skip]
    openssl(dir, &["req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
        "-nodes", "-keyout", &format!("{ca}.key"), "-out", &format!("{ca}.crt"), "-days", "2",
        "-subj", &format!("/CN={ca}")]);
}

fn signed(dir: &Path, ca: &str, name: &str, san: &str) {
    std::fs::write(
        dir.join(format!("{name}.ext")),
        format!("subjectAltName={san}\n"),
    )
    .unwrap();
    #[rustfmt::skip]
    openssl(dir, &["req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", &format!("{name}.key"), "-out", &format!("{name}.csr"),
        "-subj", &format!("/CN={name}")]);
    #[rustfmt::skip]
    openssl(dir, &["x509", "-req", "-in", &format!("{name}.csr"), "-CA", &format!("{ca}.crt"),
        "-CAkey", &format!("{ca}.key"), "-CAcreateserial", "-out", &format!("{name}.crt"),
        "-days", "2", "-extfile", &format!("{name}.ext")]);
}

/// A Zenoh file for TLS with mutual authentication: `name`'s key and certificate both to listen
/// and to connect, peers checked against `ca`.
fn zenoh_tls(dir: &Path, ca: &str, name: &str) -> String {
    let p = |f: String| dir.join(f).display().to_string();
    let text = format!(
        r#"{{ transport: {{ link: {{ tls: {{
            root_ca_certificate: "{}",
            listen_private_key: "{}", listen_certificate: "{}",
            connect_private_key: "{}", connect_certificate: "{}",
            enable_mtls: true, verify_name_on_connect: true }} }} }} }}"#,
        p(format!("{ca}.crt")),
        p(format!("{name}.key")),
        p(format!("{name}.crt")),
        p(format!("{name}.key")),
        p(format!("{name}.crt")),
    );
    let path = dir.join(format!("{name}.json5"));
    std::fs::write(&path, text).unwrap();
    path.display().to_string()
}

#[test]
fn tls_with_mutual_authentication_admits_only_hosts_the_ca_signed() {
    let Some(net) = Net::new(4) else { return };
    let (a, b, c, d) = (net.host(0), net.host(1), net.host(2), net.host(3));
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path();
    ca(certs, "robot-ca");
    ca(certs, "other-ca");
    signed(certs, "robot-ca", "a", &format!("IP:{}", a.ip));
    signed(certs, "robot-ca", "b", &format!("IP:{}", b.ip));
    signed(certs, "other-ca", "c", &format!("IP:{}", c.ip));
    let model = model(dir.path());
    let s = format!("tls-{}", std::process::id());
    let endpoint = format!("tls/{}:7448", a.ip);

    let _serve = a.serve(&model, &s, &[]);
    let z = |name| {
        zenoh_tls(
            certs,
            if name == "c" { "other-ca" } else { "robot-ca" },
            name,
        )
    };
    let _ta = a.tunnel(&[
        "--service",
        &s,
        "--listen",
        &endpoint,
        "--zenoh-config",
        &z("a"),
    ]);
    let tb = b.tunnel(&[
        "--service",
        &s,
        "--connect",
        &endpoint,
        "--zenoh-config",
        &z("b"),
    ]);
    let tc = c.tunnel(&[
        "--service",
        &s,
        "--connect",
        &endpoint,
        "--zenoh-config",
        &z("c"),
    ]);
    // Plain TCP to the TLS port.
    let td = d.tunnel(&["--service", &s, "--connect", &format!("tcp/{}:7448", a.ip)]);
    tb.wait_stderr("peer connected", Duration::from_secs(30))
        .unwrap();
    let mut on_b = b.tail(&s, &["--idle", "3"]);
    let mut on_c = c.tail(&s, &["--idle", "3"]);
    let mut on_d = d.tail(&s, &["--idle", "3"]);

    through(a, &s, &mut [&mut on_b]);
    const FRAMES: u64 = 300;
    let mut det = detector(a, &s, FRAMES, 10, 100.0);
    let got = batches(&mut on_b, 60.0);
    assert!(det.wait_exit(Duration::from_secs(30)).unwrap().success());
    assert_eq!(
        got.len() as u64,
        FRAMES,
        "B misses {:?}",
        missing(&got, FRAMES)
    );
    assert_eq!(counted_losses(&got), 0);
    for (name, tail, tunnel) in [("C", &mut on_c, &tc), ("D", &mut on_d, &td)] {
        let lines = tail.lines_until_exit(Duration::from_secs(30)).unwrap();
        assert!(lines.is_empty(), "{name} got {} batches", lines.len());
        assert!(
            !tunnel.stderr().contains("peer connected"),
            "{name}: {}",
            tunnel.stderr()
        );
    }
}
