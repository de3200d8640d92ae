//! Runs the Python vehicle's own self-test (`sitl/test_pymavlink_sim.py`,
//! about 25 s) so CI covers it; its last line is `N passed, M failed`.

use std::process::Command;

use crate::helpers::*;

#[test]
fn the_python_vehicle_self_test_passes() {
    let _machine = exclusive();
    let out = Command::new(python())
        .arg(root().join("sitl/test_pymavlink_sim.py"))
        .current_dir(root())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let all = format!("{stdout}{stderr}");
    let last = all
        .lines()
        .rev()
        .find(|l| l.contains(" passed, "))
        .unwrap_or_else(|| panic!("no summary line:\n{all}"));
    let nums: Vec<u64> = last
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    assert_eq!(nums.len(), 2, "{last}");
    assert!(nums[0] > 0, "{last}");
    assert_eq!(nums[1], 0, "{last}\n{all}");
    assert!(out.status.success(), "{all}");
}
