//! The dependency direction of DESIGN.md: transport depends on no workspace crate, agent at most
//! on transport, sim on agent and transport; the tests crate may use all.

use std::process::Command;

#[test]
fn workspace_dependencies_point_one_way() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--no-deps", "--offline"])
        .output()
        .expect("cargo metadata runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let packages = meta["packages"].as_array().expect("packages");
    let names: Vec<&str> = packages.iter().filter_map(|p| p["name"].as_str()).collect();
    let allowed = |pkg: &str| -> &[&str] {
        match pkg {
            "coloc-transport" => &[],
            "coloc-agent" => &["coloc-transport"],
            "coloc-sim" => &["coloc-agent", "coloc-transport"],
            _ => &["coloc-agent", "coloc-transport", "coloc-sim"],
        }
    };
    for p in packages {
        let name = p["name"].as_str().expect("name");
        for d in p["dependencies"].as_array().expect("dependencies") {
            let dep = d["name"].as_str().expect("dep name");
            if names.contains(&dep) {
                assert!(allowed(name).contains(&dep), "{name} must not depend on {dep}");
            }
        }
    }
    for expected in ["coloc-agent", "coloc-transport", "coloc-sim"] {
        assert!(names.contains(&expected), "workspace member {expected} missing");
    }
}
