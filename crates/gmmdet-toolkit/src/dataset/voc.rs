//! Pascal VOC: `Annotations/<id>.xml` for the ids listed in `ImageSets/Main/<set>.txt`, in the
//! standard 20-class order (the paper's VOC-OS: the first 15 known). `difficult` objects are
//! ignored ones. Image ids in [`GroundTruth`] are positions in the list; file names are the ids.

use std::path::Path;

use super::{DatasetError, GroundTruth, Image, Object};

pub const CLASSES: [&str; 20] = [
    "aeroplane",
    "bicycle",
    "bird",
    "boat",
    "bottle",
    "bus",
    "car",
    "cat",
    "chair",
    "cow",
    "diningtable",
    "dog",
    "horse",
    "motorbike",
    "person",
    "pottedplant",
    "sheep",
    "sofa",
    "train",
    "tvmonitor",
];

/// The file listing an image set's ids.
pub fn image_set_file(root: &Path, set: &str) -> std::path::PathBuf {
    root.join("ImageSets/Main").join(format!("{set}.txt"))
}

/// The ids of an image set (`ImageSets/Main/<set>.txt`).
pub fn image_set(root: &Path, set: &str) -> Result<Vec<String>, DatasetError> {
    let file = image_set_file(root, set);
    let text = std::fs::read_to_string(&file).map_err(|source| DatasetError::Io {
        file: file.clone(),
        source,
    })?;
    Ok(text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(str::to_owned)
        .collect())
}

pub fn load(root: &Path, set: &str) -> Result<GroundTruth, DatasetError> {
    let ids = image_set(root, set)?;
    let mut images = Vec::with_capacity(ids.len());
    for (i, id) in ids.into_iter().enumerate() {
        let file = root.join("Annotations").join(format!("{id}.xml"));
        let text = std::fs::read_to_string(&file).map_err(|source| DatasetError::Io {
            file: file.clone(),
            source,
        })?;
        let objects = parse(&text).map_err(|message| DatasetError::Format { file, message })?;
        images.push(Image {
            id: i as u64,
            file_name: id,
            objects,
        });
    }
    Ok(GroundTruth {
        classes: CLASSES.map(String::from).to_vec(),
        class_ids: (0..CLASSES.len() as u64).collect(),
        images,
    })
}

fn parse(text: &str) -> Result<Vec<Object>, String> {
    let doc = roxmltree::Document::parse(text).map_err(|e| format!("not XML: {e}"))?;
    let child = |n: roxmltree::Node, tag: &str| {
        n.children()
            .find(|c| c.has_tag_name(tag))
            .and_then(|c| c.text())
            .map(str::trim)
            .map(str::to_owned)
    };
    let mut objects = Vec::new();
    for (k, obj) in doc
        .descendants()
        .filter(|n| n.has_tag_name("object"))
        .enumerate()
    {
        let name = child(obj, "name").ok_or(format!("object {k}: no <name>"))?;
        let class = CLASSES
            .iter()
            .position(|c| *c == name)
            .ok_or(format!("object {k}: unknown class {name:?}"))?;
        let difficult = child(obj, "difficult").is_some_and(|d| d == "1");
        let bb = obj
            .children()
            .find(|c| c.has_tag_name("bndbox"))
            .ok_or(format!("object {k}: no <bndbox>"))?;
        let mut b = [0.0; 4];
        for (v, tag) in b.iter_mut().zip(["xmin", "ymin", "xmax", "ymax"]) {
            *v = child(bb, tag)
                .and_then(|t| t.parse().ok())
                .ok_or(format!("object {k}: bad <{tag}>"))?;
        }
        objects.push(Object {
            bbox: b,
            class,
            ignore: difficult,
        });
    }
    Ok(objects)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_objects_and_difficult_flags_and_names_bad_entries() {
        let xml = "<annotation><filename>1.jpg</filename>\
            <object><name>dog</name><difficult>0</difficult><bndbox><xmin>1</xmin><ymin>2</ymin><xmax>30</xmax><ymax>40</ymax></bndbox></object>\
            <object><name>pottedplant</name><difficult>1</difficult><bndbox><xmin>5</xmin><ymin>5</ymin><xmax>9</xmax><ymax>9</ymax></bndbox></object>\
            </annotation>";
        let o = parse(xml).unwrap();
        assert_eq!(
            o[0],
            Object {
                bbox: [1.0, 2.0, 30.0, 40.0],
                class: 11,
                ignore: false
            }
        );
        assert_eq!((o[1].class, o[1].ignore), (15, true));
        assert!(
            parse("<annotation><object><name>unicorn</name></object></annotation>")
                .unwrap_err()
                .contains(r#"object 0: unknown class "unicorn""#)
        );
        assert!(parse("<annotation><object><name>dog</name><bndbox><xmin>a</xmin></bndbox></object></annotation>").unwrap_err().contains("bad <xmin>"));
        assert!(parse("<annotation").unwrap_err().contains("not XML"));
    }
}
