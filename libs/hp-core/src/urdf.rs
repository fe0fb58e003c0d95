//! A URDF parser for kinematics: links, joints, origins, axes, limits, mimic.
//!
//! It tolerates what real URDFs do (nameless `<material>` elements, CRLF line endings,
//! decimals with 30 digits, meshes it never reads) and rejects what breaks kinematics (a
//! joint whose parent or child link does not exist, a link with two parents, a cycle, no
//! or several roots), naming the joint or link.

use std::collections::BTreeMap;

use nalgebra::Vector3;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UrdfError {
    #[error("not XML: {0}")]
    Xml(String),
    #[error("the root element is <{0}>, not <robot>")]
    NotARobot(String),
    #[error("{element} without a `name`")]
    Nameless { element: &'static str },
    #[error("joint `{joint}`: {what}")]
    BadJoint { joint: String, what: String },
    #[error("joint `{joint}` names link `{link}`, which does not exist")]
    MissingLink { joint: String, link: String },
    #[error("link `{link}` is the child of two joints: `{a}` and `{b}`")]
    TwoParents { link: String, a: String, b: String },
    #[error("the kinematic tree has a cycle through link `{link}`")]
    Cycle { link: String },
    #[error("the URDF has no root link")]
    NoRoot,
    #[error("the URDF has several root links: {0:?}")]
    SeveralRoots(Vec<String>),
    #[error("joint `{joint}` mimics `{target}`, which is not an actuated joint")]
    BadMimic { joint: String, target: String },
    #[error("duplicate {element} name `{name}`")]
    Duplicate { element: &'static str, name: String },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JointType {
    Revolute,
    Continuous,
    Prismatic,
    Fixed,
}

impl JointType {
    pub fn is_actuated(self) -> bool {
        self != JointType::Fixed
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Mimic {
    pub joint: String,
    pub multiplier: f64,
    pub offset: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    pub name: String,
    pub kind: JointType,
    pub parent: String,
    pub child: String,
    pub origin_xyz: Vector3<f64>,
    pub origin_rpy: Vector3<f64>,
    /// Unit axis in the joint frame.
    pub axis: Vector3<f64>,
    /// `(lower, upper)`; continuous joints get `(-π, π)` for sampling and clamping.
    pub limit: Option<(f64, f64)>,
    /// `<limit velocity>` (rad/s or m/s), where given.
    pub velocity: Option<f64>,
    pub mimic: Option<Mimic>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Urdf {
    pub name: String,
    /// Link names in document order.
    pub links: Vec<String>,
    /// Joints in document order.
    pub joints: Vec<Joint>,
    pub root: String,
}

fn parse_vec3(joint: &str, what: &str, s: &str) -> Result<Vector3<f64>, UrdfError> {
    let vals: Vec<f64> = s
        .split_whitespace()
        .map(str::parse::<f64>)
        .collect::<Result<_, _>>()
        .map_err(|e| UrdfError::BadJoint {
            joint: joint.to_string(),
            what: format!("{what} `{s}`: {e}"),
        })?;
    if vals.len() != 3 || vals.iter().any(|v| !v.is_finite()) {
        return Err(UrdfError::BadJoint {
            joint: joint.to_string(),
            what: format!("{what} `{s}` is not three finite numbers"),
        });
    }
    Ok(Vector3::new(vals[0], vals[1], vals[2]))
}

fn parse_f64(joint: &str, what: &str, s: &str) -> Result<f64, UrdfError> {
    let v: f64 = s.trim().parse().map_err(|e| UrdfError::BadJoint {
        joint: joint.to_string(),
        what: format!("{what} `{s}`: {e}"),
    })?;
    if !v.is_finite() {
        return Err(UrdfError::BadJoint {
            joint: joint.to_string(),
            what: format!("{what} is not finite"),
        });
    }
    Ok(v)
}

impl Urdf {
    pub fn parse(text: &str) -> Result<Urdf, UrdfError> {
        let doc = roxmltree::Document::parse_with_options(
            text,
            roxmltree::ParsingOptions {
                allow_dtd: true,
                ..Default::default()
            },
        )
        .map_err(|e| UrdfError::Xml(e.to_string()))?;
        let robot = doc.root_element();
        if robot.tag_name().name() != "robot" {
            return Err(UrdfError::NotARobot(robot.tag_name().name().to_string()));
        }
        let name = robot.attribute("name").unwrap_or_default().to_string();
        let mut links = Vec::new();
        let mut joints = Vec::new();
        for node in robot.children().filter(|n| n.is_element()) {
            match node.tag_name().name() {
                "link" => {
                    let n = node
                        .attribute("name")
                        .ok_or(UrdfError::Nameless { element: "link" })?;
                    links.push(n.to_string());
                }
                "joint" => joints.push(parse_joint(node)?),
                _ => {} // materials, transmissions, gazebo tags: not kinematics
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        for l in &links {
            if !seen.insert(l.as_str()) {
                return Err(UrdfError::Duplicate {
                    element: "link",
                    name: l.clone(),
                });
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        for j in &joints {
            if !seen.insert(j.name.as_str()) {
                return Err(UrdfError::Duplicate {
                    element: "joint",
                    name: j.name.clone(),
                });
            }
        }
        let link_set: std::collections::BTreeSet<&str> = links.iter().map(String::as_str).collect();
        let mut parent_of: BTreeMap<&str, &str> = BTreeMap::new();
        for j in &joints {
            for l in [&j.parent, &j.child] {
                if !link_set.contains(l.as_str()) {
                    return Err(UrdfError::MissingLink {
                        joint: j.name.clone(),
                        link: l.clone(),
                    });
                }
            }
            if let Some(a) = parent_of.insert(j.child.as_str(), j.name.as_str()) {
                return Err(UrdfError::TwoParents {
                    link: j.child.clone(),
                    a: a.to_string(),
                    b: j.name.clone(),
                });
            }
        }
        for j in &joints {
            if let Some(m) = &j.mimic
                && !joints
                    .iter()
                    .any(|t| t.name == m.joint && t.kind.is_actuated())
            {
                return Err(UrdfError::BadMimic {
                    joint: j.name.clone(),
                    target: m.joint.clone(),
                });
            }
        }
        // Every link must reach a root by following parents without revisiting.
        let joint_by_name: BTreeMap<&str, &Joint> =
            joints.iter().map(|j| (j.name.as_str(), j)).collect();
        for l in &links {
            let mut cur = l.as_str();
            let mut steps = 0;
            while let Some(j) = parent_of.get(cur) {
                cur = joint_by_name[j].parent.as_str();
                steps += 1;
                if steps > links.len() {
                    return Err(UrdfError::Cycle { link: l.clone() });
                }
            }
        }
        let roots: Vec<String> = links
            .iter()
            .filter(|l| !parent_of.contains_key(l.as_str()))
            .cloned()
            .collect();
        let root = match roots.len() {
            0 => return Err(UrdfError::NoRoot),
            1 => roots[0].clone(),
            _ => return Err(UrdfError::SeveralRoots(roots)),
        };
        Ok(Urdf {
            name,
            links,
            joints,
            root,
        })
    }

    pub fn joint(&self, name: &str) -> Option<&Joint> {
        self.joints.iter().find(|j| j.name == name)
    }

    /// Actuated joints in document order.
    pub fn file_order(&self) -> Vec<&str> {
        self.joints
            .iter()
            .filter(|j| j.kind.is_actuated())
            .map(|j| j.name.as_str())
            .collect()
    }

    /// Every joint (fixed too) in pinocchio's traversal order: depth first from the root,
    /// the child joints of each link sorted by joint name (urdfdom keeps them in a
    /// `std::map`).
    pub fn traversal_order(&self) -> Vec<&Joint> {
        let mut children: BTreeMap<&str, Vec<&Joint>> = BTreeMap::new();
        for j in &self.joints {
            children.entry(j.parent.as_str()).or_default().push(j);
        }
        for v in children.values_mut() {
            v.sort_by(|a, b| a.name.as_bytes().cmp(b.name.as_bytes()));
        }
        let mut out = Vec::with_capacity(self.joints.len());
        let mut stack: Vec<&Joint> = children
            .get(self.root.as_str())
            .map(|v| v.iter().rev().copied().collect())
            .unwrap_or_default();
        while let Some(j) = stack.pop() {
            out.push(j);
            if let Some(c) = children.get(j.child.as_str()) {
                stack.extend(c.iter().rev().copied());
            }
        }
        out
    }

    /// Actuated joints in pinocchio's order (its `model.names[1:]`).
    pub fn pinocchio_order(&self) -> Vec<&str> {
        self.traversal_order()
            .into_iter()
            .filter(|j| j.kind.is_actuated())
            .map(|j| j.name.as_str())
            .collect()
    }
}

fn parse_joint(node: roxmltree::Node<'_, '_>) -> Result<Joint, UrdfError> {
    let name = node
        .attribute("name")
        .ok_or(UrdfError::Nameless { element: "joint" })?
        .to_string();
    let bad = |what: String| UrdfError::BadJoint {
        joint: name.clone(),
        what,
    };
    let kind = match node.attribute("type") {
        Some("revolute") => JointType::Revolute,
        Some("continuous") => JointType::Continuous,
        Some("prismatic") => JointType::Prismatic,
        Some("fixed") => JointType::Fixed,
        Some(other) => return Err(bad(format!("unsupported joint type `{other}`"))),
        None => return Err(bad("no `type`".into())),
    };
    let child_el = |tag: &str| node.children().find(|c| c.has_tag_name(tag));
    let link_of = |tag: &str| -> Result<String, UrdfError> {
        child_el(tag)
            .and_then(|c| c.attribute("link"))
            .map(str::to_string)
            .ok_or_else(|| bad(format!("no <{tag} link=…>")))
    };
    let parent = link_of("parent")?;
    let child = link_of("child")?;
    let (mut xyz, mut rpy) = (Vector3::zeros(), Vector3::zeros());
    if let Some(o) = child_el("origin") {
        if let Some(s) = o.attribute("xyz") {
            xyz = parse_vec3(&name, "origin xyz", s)?;
        }
        if let Some(s) = o.attribute("rpy") {
            rpy = parse_vec3(&name, "origin rpy", s)?;
        }
    }
    let mut axis = Vector3::new(1.0, 0.0, 0.0);
    if let Some(a) = child_el("axis").and_then(|a| a.attribute("xyz")) {
        axis = parse_vec3(&name, "axis", a)?;
    }
    if kind.is_actuated() {
        let n = axis.norm();
        if n < 1e-12 {
            return Err(bad("zero axis".into()));
        }
        axis /= n;
    }
    let limit = match kind {
        JointType::Fixed => None,
        JointType::Continuous => Some((-std::f64::consts::PI, std::f64::consts::PI)),
        _ => {
            let l = child_el("limit").ok_or_else(|| bad("no <limit>".into()))?;
            let lower = l
                .attribute("lower")
                .map_or(Ok(0.0), |s| parse_f64(&name, "lower", s))?;
            let upper = l
                .attribute("upper")
                .map_or(Ok(0.0), |s| parse_f64(&name, "upper", s))?;
            if lower > upper {
                return Err(bad(format!("limit lower {lower} > upper {upper}")));
            }
            Some((lower, upper))
        }
    };
    let velocity = match (
        kind,
        child_el("limit").and_then(|l| l.attribute("velocity")),
    ) {
        (JointType::Fixed, _) | (_, None) => None,
        (_, Some(v)) => {
            let v = parse_f64(&name, "velocity", v)?;
            if v < 0.0 {
                return Err(bad(format!("negative velocity limit {v}")));
            }
            Some(v)
        }
    };
    let mimic = match child_el("mimic") {
        Some(m) => Some(Mimic {
            joint: m
                .attribute("joint")
                .ok_or_else(|| bad("<mimic> without `joint`".into()))?
                .to_string(),
            multiplier: m
                .attribute("multiplier")
                .map_or(Ok(1.0), |s| parse_f64(&name, "mimic multiplier", s))?,
            offset: m
                .attribute("offset")
                .map_or(Ok(0.0), |s| parse_f64(&name, "mimic offset", s))?,
        }),
        None => None,
    };
    Ok(Joint {
        name,
        kind,
        parent,
        child,
        origin_xyz: xyz,
        origin_rpy: rpy,
        axis,
        limit,
        velocity,
        mimic,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot(joints: &str) -> String {
        format!(
            "<robot name=\"t\">\r\n<material/>\r\n<link name=\"a\"/><link name=\"b\"/><link name=\"c\"/>{joints}</robot>"
        )
    }

    #[test]
    fn tolerates_real_urdf_habits() {
        let u = Urdf::parse(&robot(
            r#"<joint name="z" type="revolute"><parent link="a"/><child link="b"/>
               <origin xyz="0 0 0.1" rpy="0 0 1.5707963267948966192313216916398"/><axis xyz="0 0 2"/>
               <limit lower="-1" upper="1"/></joint>
               <joint name="y" type="revolute"><parent link="a"/><child link="c"/><limit lower="0" upper="1"/>
               <mimic joint="z" multiplier="1.6"/></joint>"#,
        ))
        .unwrap();
        assert_eq!(u.root, "a");
        assert_eq!(u.file_order(), vec!["z", "y"]);
        assert_eq!(u.pinocchio_order(), vec!["y", "z"]);
        let z = u.joint("z").unwrap();
        assert_eq!(z.axis, Vector3::new(0.0, 0.0, 1.0));
        assert_eq!(z.origin_rpy[2], std::f64::consts::FRAC_PI_2);
        assert_eq!(
            u.joint("y").unwrap().mimic.as_ref().unwrap().multiplier,
            1.6
        );
    }

    #[test]
    fn broken_trees_are_named_errors() {
        let j = |n: &str, p: &str, c: &str| {
            format!(
                r#"<joint name="{n}" type="fixed"><parent link="{p}"/><child link="{c}"/></joint>"#
            )
        };
        assert_eq!(
            Urdf::parse(&robot(&j("j", "a", "nope"))).unwrap_err(),
            UrdfError::MissingLink {
                joint: "j".into(),
                link: "nope".into()
            }
        );
        assert!(matches!(
            Urdf::parse(&robot(&format!(
                "{}{}",
                j("j1", "a", "b"),
                j("j2", "c", "b")
            )))
            .unwrap_err(),
            UrdfError::TwoParents { .. }
        ));
        assert!(matches!(
            Urdf::parse(&robot(&format!(
                "{}{}{}",
                j("j1", "a", "b"),
                j("j2", "b", "c"),
                j("j3", "c", "a")
            )))
            .unwrap_err(),
            UrdfError::Cycle { .. } | UrdfError::NoRoot
        ));
        assert!(matches!(
            Urdf::parse(&robot(&j("j1", "a", "b"))).unwrap_err(),
            UrdfError::SeveralRoots(_)
        ));
        assert!(matches!(
            Urdf::parse("<robot><link/></robot>"),
            Err(UrdfError::Nameless { .. })
        ));
        assert!(matches!(Urdf::parse("not xml"), Err(UrdfError::Xml(_))));
        let bad_num = robot(
            r#"<joint name="q" type="revolute"><parent link="a"/><child link="b"/><limit lower="x" upper="1"/></joint>"#,
        );
        assert!(
            matches!(Urdf::parse(&bad_num), Err(UrdfError::BadJoint { joint, .. }) if joint == "q")
        );
    }
}
