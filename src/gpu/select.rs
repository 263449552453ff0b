//! Device choice: discrete GPU, else integrated, else virtual, else CPU (lavapipe);
//! `GSRELOC_DEVICE=<substring>` picks one by name instead.

use ash::vk;

use super::error::{vk_err, GpuError, GpuResult};

#[derive(Debug, Clone)]
pub struct DeviceCandidate {
    pub physical: vk::PhysicalDevice,
    pub name: String,
    pub kind: vk::PhysicalDeviceType,
    /// First queue family with compute, preferring one with timestamps.
    pub compute_family: u32,
}

impl DeviceCandidate {
    /// Every device that has a compute queue.
    pub fn enumerate(instance: &ash::Instance) -> GpuResult<Vec<DeviceCandidate>> {
        // SAFETY: the instance is alive for the whole call.
        let physicals = unsafe { instance.enumerate_physical_devices() }
            .map_err(vk_err("vkEnumeratePhysicalDevices"))?;
        let mut out = Vec::new();
        for physical in physicals {
            // SAFETY: `physical` was enumerated from this instance.
            let props = unsafe { instance.get_physical_device_properties(physical) };
            let name = props
                .device_name_as_c_str()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|_| "(unnamed device)".into());
            let families =
                // SAFETY: `physical` was enumerated from this instance.
                unsafe { instance.get_physical_device_queue_family_properties(physical) };
            let compute: Vec<(u32, &vk::QueueFamilyProperties)> = families
                .iter()
                .enumerate()
                .filter(|(_, f)| f.queue_flags.contains(vk::QueueFlags::COMPUTE))
                .map(|(i, f)| (i as u32, f))
                .collect();
            let family = compute
                .iter()
                .find(|(_, f)| f.timestamp_valid_bits > 0)
                .or(compute.first())
                .map(|(i, _)| *i);
            if let Some(compute_family) = family {
                out.push(DeviceCandidate {
                    physical,
                    name,
                    kind: props.device_type,
                    compute_family,
                });
            }
        }
        Ok(out)
    }

    pub fn kind_name(&self) -> &'static str {
        match self.kind {
            vk::PhysicalDeviceType::DISCRETE_GPU => "discrete GPU",
            vk::PhysicalDeviceType::INTEGRATED_GPU => "integrated GPU",
            vk::PhysicalDeviceType::VIRTUAL_GPU => "virtual GPU",
            vk::PhysicalDeviceType::CPU => "CPU",
            _ => "other",
        }
    }

    pub fn label(&self) -> String {
        format!("{} ({})", self.name, self.kind_name())
    }

    fn rank(&self) -> u32 {
        match self.kind {
            vk::PhysicalDeviceType::DISCRETE_GPU => 0,
            vk::PhysicalDeviceType::INTEGRATED_GPU => 1,
            vk::PhysicalDeviceType::VIRTUAL_GPU => 2,
            vk::PhysicalDeviceType::CPU => 3,
            _ => 4,
        }
    }
}

/// With a filter: the first device whose name contains it (case-insensitive), or an error
/// listing every device. Without: the best-ranked device, first enumerated on ties.
pub fn choose_device<'a>(
    candidates: &'a [DeviceCandidate],
    filter: Option<&str>,
) -> GpuResult<&'a DeviceCandidate> {
    match filter {
        Some(wanted) => {
            let needle = wanted.to_lowercase();
            candidates
                .iter()
                .find(|c| c.name.to_lowercase().contains(&needle))
                .ok_or_else(|| GpuError::UnknownDevice {
                    wanted: wanted.to_string(),
                    available: candidates.iter().map(|c| c.label()).collect(),
                })
        }
        None => candidates
            .iter()
            .enumerate()
            .min_by_key(|(i, c)| (c.rank(), *i))
            .map(|(_, c)| c)
            .ok_or(GpuError::NoDevice),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn candidate(name: &str, kind: vk::PhysicalDeviceType) -> DeviceCandidate {
        DeviceCandidate {
            physical: vk::PhysicalDevice::null(),
            name: name.into(),
            kind,
            compute_family: 0,
        }
    }

    #[test]
    fn prefers_discrete_then_integrated_then_cpu() {
        let list = vec![
            candidate("llvmpipe", vk::PhysicalDeviceType::CPU),
            candidate("Intel UHD", vk::PhysicalDeviceType::INTEGRATED_GPU),
            candidate("NVIDIA H100", vk::PhysicalDeviceType::DISCRETE_GPU),
        ];
        assert_eq!(choose_device(&list, None).unwrap().name, "NVIDIA H100");
        assert_eq!(choose_device(&list[..2], None).unwrap().name, "Intel UHD");
        assert_eq!(choose_device(&list[..1], None).unwrap().name, "llvmpipe");
        assert!(matches!(choose_device(&[], None), Err(GpuError::NoDevice)));
    }

    #[test]
    fn filter_matches_by_case_insensitive_substring() {
        let list = vec![
            candidate("NVIDIA H100", vk::PhysicalDeviceType::DISCRETE_GPU),
            candidate(
                "llvmpipe (LLVM 15.0.6, 256 bits)",
                vk::PhysicalDeviceType::CPU,
            ),
        ];
        assert_eq!(
            choose_device(&list, Some("LLVMPIPE")).unwrap().name,
            list[1].name
        );
    }

    #[test]
    fn unknown_filter_lists_the_devices() {
        let list = vec![
            candidate("NVIDIA H100", vk::PhysicalDeviceType::DISCRETE_GPU),
            candidate("llvmpipe", vk::PhysicalDeviceType::CPU),
        ];
        let err = choose_device(&list, Some("radeon")).unwrap_err();
        let text = err.to_string();
        assert!(text.contains("\"radeon\""), "{text}");
        assert!(text.contains("NVIDIA H100 (discrete GPU)"), "{text}");
        assert!(text.contains("llvmpipe (CPU)"), "{text}");
    }
}
