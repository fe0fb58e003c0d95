pub fn hwm(tag: &str) {
    if std::env::var_os("HP_HWM").is_none() {
        return;
    }
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let get = |k: &str| {
        s.lines()
            .find(|l| l.starts_with(k))
            .unwrap_or("")
            .split_whitespace()
            .nth(1)
            .unwrap_or("")
            .to_string()
    };
    eprintln!("HWM {tag}: hwm {} rss {} KB", get("VmHWM:"), get("VmRSS:"));
}
