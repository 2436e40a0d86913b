//! What the machine runs in: a virtual machine or a container, from systemd-detect-virt, cpuinfo and DMI.

use crate::item::{Item, VIRTUALISATION};
use crate::root::{Root, UNREADABLE_FIX};

/// What the machine runs in.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Virt {
    /// The evidence of a hypervisor (`systemd-detect-virt --vm: kvm`, `cpuinfo flag hypervisor`, ...).
    pub vm: Vec<String>,
    /// The container, if any (`systemd-detect-virt --container`).
    pub container: Option<String>,
    /// Sources that could not be read.
    pub unreadable: Vec<String>,
    /// Whether any source could be read.
    pub read_any: bool,
}

impl Virt {
    pub fn is_vm(&self) -> bool {
        !self.vm.is_empty()
    }
}

/// Names in DMI's vendor or product that mean a virtual machine.
const VM_DMI_NAMES: &[&str] = &[
    "QEMU",
    "KVM",
    "VMware",
    "VirtualBox",
    "innotek",
    "Xen",
    "Virtual Machine",
    "Hyper-V",
    "Parallels",
    "BHYVE",
    "Bochs",
    "OpenStack",
    "Google Compute Engine",
];

/// Reads what the machine runs in: `systemd-detect-virt` (if the root has it), /sys/hypervisor, the cpuinfo
/// `hypervisor` flag and DMI.
pub fn detect_virt(root: &Root) -> Virt {
    let mut virt = Virt::default();
    if let Some(tool) = &root.detect_virt {
        let ask = |flag: &str| {
            let output = std::process::Command::new(tool).arg(flag).stdin(std::process::Stdio::null()).output().ok()?;
            Some(String::from_utf8_lossy(&output.stdout).trim().to_owned())
        };
        if let Some(vm) = ask("--vm") {
            virt.read_any = true;
            if !vm.is_empty() && vm != "none" {
                virt.vm.push(format!("systemd-detect-virt --vm: {vm}"));
            }
        }
        if let Some(container) = ask("--container") {
            virt.container = Some(container).filter(|c| !c.is_empty() && c != "none");
        }
    }
    if let Ok(kind) = root.read_trimmed("/sys/hypervisor/type") {
        virt.read_any = true;
        if !kind.is_empty() {
            virt.vm.push(format!("/sys/hypervisor/type: {kind}"));
        }
    }
    match root.read("/proc/cpuinfo") {
        Ok(text) => {
            virt.read_any = true;
            let flagged = text
                .lines()
                .filter(|l| l.starts_with("flags"))
                .any(|l| l.split(':').nth(1).is_some_and(|f| f.split_whitespace().any(|f| f == "hypervisor")));
            if flagged {
                virt.vm.push("cpuinfo flag hypervisor".into());
            }
        }
        Err(error) => virt.unreadable.push(error),
    }
    let dmi: Vec<String> = ["sys_vendor", "product_name"]
        .iter()
        .filter_map(|f| root.read_trimmed(&format!("/sys/class/dmi/id/{f}")).ok())
        .filter(|v| !v.is_empty())
        .collect();
    if !dmi.is_empty() {
        virt.read_any = true;
        let dmi = dmi.join(" ");
        if VM_DMI_NAMES.iter().any(|name| dmi.contains(name)) {
            virt.vm.push(format!("DMI: {dmi}"));
        }
    }
    virt
}

/// Virtualisation: none passes (a container alone too); a hypervisor warns.
pub fn check_virtualisation(virt: &Virt) -> Item {
    let container = virt.container.as_ref().map(|c| format!("; in a container ({c})")).unwrap_or_default();
    if virt.is_vm() {
        return Item::warn(
            VIRTUALISATION,
            format!(
                "a virtual machine ({}): the host can take the vCPU away at any moment{container}",
                virt.vm.join(", ")
            ),
            "bare metal for a deployment; otherwise dedicated host cores for the vCPUs (pinned, not \
             overcommitted), the vCPU threads at real-time priority on the host",
        );
    }
    if !virt.read_any {
        return Item::warn(VIRTUALISATION, virt.unreadable.join("; "), UNREADABLE_FIX);
    }
    let container = virt
        .container
        .as_ref()
        .map(|c| format!("; in a container ({c}), which puts no hypervisor in the way"))
        .unwrap_or_default();
    Item::pass(VIRTUALISATION, format!("no hypervisor found{container}"))
}

#[cfg(test)]
pub(crate) mod testing {
    pub(crate) const CPUINFO_VM: (&str, &str) = ("/proc/cpuinfo", "processor\t: 0\nflags\t\t: fpu tsc hypervisor lm\n");
    pub(crate) const CPUINFO_METAL: (&str, &str) = ("/proc/cpuinfo", "processor\t: 0\nflags\t\t: fpu tsc lm\n");
}

#[cfg(test)]
mod tests {
    use super::testing::{CPUINFO_METAL, CPUINFO_VM};
    use super::*;
    use crate::item::Verdict;
    use crate::root::testing::Fake;

    /// (what, the files of the fake tree, the check, its verdict, a piece of its `found`).
    type VirtCase<'a> = (&'a str, Vec<(&'a str, &'a str)>, fn(&Root) -> Item, Verdict, &'a str);

    #[test]
    fn virtualisation_gives_its_verdict_on_fake_trees() {
        use Verdict::{Pass, Warn};
        let virt: fn(&Root) -> Item = |root| check_virtualisation(&detect_virt(root));
        let cases: Vec<VirtCase> = vec![
            ("hypervisor flag", vec![CPUINFO_VM], virt, Warn, "cpuinfo flag hypervisor"),
            ("bare metal", vec![CPUINFO_METAL], virt, Pass, "no hypervisor found"),
            ("DMI", vec![CPUINFO_METAL, ("/sys/class/dmi/id/sys_vendor", "QEMU\n")], virt, Warn, "DMI: QEMU"),
            ("Xen", vec![CPUINFO_METAL, ("/sys/hypervisor/type", "xen\n")], virt, Warn, "/sys/hypervisor/type: xen"),
            ("virtualisation unreadable", vec![], virt, Warn, "could not read /proc/cpuinfo"),
        ];
        for (what, files, check, verdict, needle) in cases {
            let fake = Fake::with(&files);
            let item = check(&fake.root());
            assert_eq!(item.verdict, verdict, "{what}: {item:?}");
            assert!(item.found.contains(needle), "{what}: `{}` lacks `{needle}`", item.found);
            assert_eq!(item.fix.is_some(), verdict != Pass, "{what}: a fix exactly when not PASS: {item:?}");
        }
    }
}
