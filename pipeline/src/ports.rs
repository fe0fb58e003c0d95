//! `Ports<V>`: a map from names to values, kept as a sorted `Vec`.
//!
//! Tasks have one or two ports, and a build at 10k episodes holds tens of thousands of
//! these maps (per task, in the old and the new lock): a `BTreeMap` allocates a whole
//! 11-slot node for one entry (about 0.5 KiB), a `Vec` of one pair allocates that pair.
//! A lock stage's tasks are one too: read in name order, a `BTreeMap` of them left its
//! nodes about half full (at 100k episodes, 70 MB of nodes for 32 MB of entries).
//! Serialised as a JSON object with sorted keys, exactly as the `BTreeMap` it replaces,
//! so `hp.lock/1` files do not change.

use std::fmt;

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

#[derive(Clone, PartialEq, Eq)]
pub struct Ports<V>(Vec<(String, V)>);

impl<V> Default for Ports<V> {
    fn default() -> Self {
        Ports(Vec::new())
    }
}

impl<V> Ports<V> {
    pub fn new() -> Self {
        Ports(Vec::new())
    }

    fn find(&self, k: &str) -> Result<usize, usize> {
        self.0.binary_search_by(|(p, _)| p.as_str().cmp(k))
    }

    pub fn get(&self, k: &str) -> Option<&V> {
        self.find(k).ok().map(|i| &self.0[i].1)
    }

    pub fn contains_key(&self, k: &str) -> bool {
        self.find(k).is_ok()
    }

    pub fn insert(&mut self, k: String, v: V) {
        match self.find(&k) {
            Ok(i) => self.0[i].1 = v,
            Err(i) => self.0.insert(i, (k, v)),
        }
    }

    pub fn iter(&self) -> impl Iterator<Item = (&String, &V)> {
        self.0.iter().map(|(k, v)| (k, v))
    }

    pub fn keys(&self) -> impl Iterator<Item = &String> {
        self.0.iter().map(|(k, _)| k)
    }

    pub fn values(&self) -> impl Iterator<Item = &V> {
        self.0.iter().map(|(_, v)| v)
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    pub fn clear(&mut self) {
        self.0.clear();
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// No room past its pairs: one held per task that ran, whose first insert made room
    /// for four (224 bytes for one pair of a digest; 9 MB at 20k episodes).
    pub fn shrink_to_fit(&mut self) {
        self.0.shrink_to_fit();
    }

    /// From pairs in any order; of equal names the last wins (as inserting them one by
    /// one would). Pairs already in order (a lock file's, a walk's) are taken as they
    /// are: no copy, no insertion in the middle.
    pub fn from_pairs(mut v: Vec<(String, V)>) -> Self {
        if !v.windows(2).all(|w| w[0].0 < w[1].0) {
            // Stable: equal names keep their order, so the last of them is the one kept.
            v.sort_by(|a, b| a.0.cmp(&b.0));
            let mut out: Vec<(String, V)> = Vec::with_capacity(v.len());
            for e in v {
                match out.last_mut() {
                    Some(l) if l.0 == e.0 => *l = e,
                    _ => out.push(e),
                }
            }
            v = out;
        }
        v.shrink_to_fit();
        Ports(v)
    }
}

impl<V> FromIterator<(String, V)> for Ports<V> {
    fn from_iter<I: IntoIterator<Item = (String, V)>>(it: I) -> Self {
        Ports::from_pairs(it.into_iter().collect())
    }
}

impl<V> IntoIterator for Ports<V> {
    type Item = (String, V);
    type IntoIter = std::vec::IntoIter<(String, V)>;
    fn into_iter(self) -> Self::IntoIter {
        self.0.into_iter()
    }
}

impl<'a, V> IntoIterator for &'a Ports<V> {
    type Item = (&'a String, &'a V);
    type IntoIter = std::iter::Map<
        std::slice::Iter<'a, (String, V)>,
        fn(&'a (String, V)) -> (&'a String, &'a V),
    >;
    fn into_iter(self) -> Self::IntoIter {
        self.0.iter().map(|(k, v)| (k, v))
    }
}

impl<V> std::ops::Index<&str> for Ports<V> {
    type Output = V;
    fn index(&self, k: &str) -> &V {
        self.get(k).expect("no such port")
    }
}

impl<V: fmt::Debug> fmt::Debug for Ports<V> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_map().entries(self.iter()).finish()
    }
}

impl<V: Serialize> Serialize for Ports<V> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de, V: Deserialize<'de>> Deserialize<'de> for Ports<V> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V_<V>(std::marker::PhantomData<V>);
        impl<'de, V: Deserialize<'de>> Visitor<'de> for V_<V> {
            type Value = Ports<V>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a map from port names")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> Result<Ports<V>, A::Error> {
                let mut v: Vec<(String, V)> =
                    Vec::with_capacity(a.size_hint().unwrap_or(0).min(16));
                while let Some(e) = a.next_entry::<String, V>()? {
                    v.push(e);
                }
                Ok(Ports::from_pairs(v))
            }
        }
        d.deserialize_map(V_(std::marker::PhantomData))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serialises_like_a_sorted_map() {
        let p: Ports<String> = [("b", "2"), ("a", "1"), ("c", "3"), ("a", "0")]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        let bt: std::collections::BTreeMap<String, String> =
            p.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        let text = serde_json::to_string(&p).unwrap();
        assert_eq!(text, serde_json::to_string(&bt).unwrap());
        assert_eq!(text, r#"{"a":"0","b":"2","c":"3"}"#);
        let back: Ports<String> = serde_json::from_str(r#"{"c":"3","a":"0","b":"2"}"#).unwrap();
        assert_eq!(back, p);
        assert_eq!(p["b"], "2");
        assert!(p.get("z").is_none());
        // Duplicates in a file: the last wins, as in a `BTreeMap`.
        let dup: Ports<String> = serde_json::from_str(r#"{"b":"1","a":"0","b":"2"}"#).unwrap();
        let bt: std::collections::BTreeMap<String, String> =
            serde_json::from_str(r#"{"b":"1","a":"0","b":"2"}"#).unwrap();
        assert_eq!(
            serde_json::to_string(&dup).unwrap(),
            serde_json::to_string(&bt).unwrap()
        );
        assert_eq!(dup.len(), 2);
    }

    #[test]
    fn pairs_in_order_are_kept_and_others_sorted() {
        let sorted: Vec<(String, u32)> = (0..1000).map(|i| (format!("ep_{i:04}"), i)).collect();
        let p = Ports::from_pairs(sorted.clone());
        assert_eq!(p.len(), 1000);
        assert_eq!(p.get("ep_0500"), Some(&500));
        let mut shuffled = sorted;
        shuffled.reverse();
        shuffled.push(("ep_0007".to_string(), 7000));
        let q = Ports::from_pairs(shuffled);
        assert_eq!(q.len(), 1000);
        assert_eq!(q.get("ep_0007"), Some(&7000));
        assert!(q.iter().zip(q.iter().skip(1)).all(|(a, b)| a.0 < b.0));
    }
}
