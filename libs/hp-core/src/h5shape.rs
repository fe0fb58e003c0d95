//! What an HDF5 file says about its datasets' sizes, checked before anything is read into
//! memory.
//!
//! An HDF5 header states each dataset's shape, and a chunked dataset whose chunks were
//! never written costs nothing on disk: a file of a few kilobytes can declare a
//! `(2³³, 128)` float32 table (4 TiB) that `read_raw` would try to allocate. So every
//! dataset a stage reads whole goes through [`read_bytes`] first: the shape's product is
//! computed with checked arithmetic, and the logical size must stay within
//! [`MAX_INFLATION`] × the bytes the dataset occupies in the file (a compression ratio no
//! PH2D file comes near; zero-padded JPEG rows under gzip reach ~10×), with a floor of
//! [`FLOOR_BYTES`] for small datasets, and within [`MAX_BYTES`] in any case.
//! [`ph2d_shapes`] holds the PH2D processed layout's shape rules, so that `ingest-human`
//! and the `hdf5-shape` fuzz target run the same code.

/// A dataset's size as its file states it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DatasetInfo {
    /// Dimensions, outermost first.
    pub shape: Vec<u64>,
    /// Bytes per element (the stored type's size).
    pub elem_bytes: u64,
    /// Bytes the dataset's data occupy in the file (`H5Dget_storage_size`).
    pub storage_bytes: u64,
}

/// Largest ratio of a dataset's logical bytes to its bytes in the file.
pub const MAX_INFLATION: u64 = 1024;
/// Logical bytes any dataset may have whatever it occupies (small fill-value datasets).
pub const FLOOR_BYTES: u64 = 1 << 20;
/// Largest dataset read whole, in bytes (a 400-frame stereo PH2D episode is ~30 MB).
pub const MAX_BYTES: u64 = 4 << 30;

/// The bytes reading `d` whole allocates, or why it must not be read.
pub fn read_bytes(key: &str, d: &DatasetInfo) -> Result<usize, String> {
    let elems = d
        .shape
        .iter()
        .try_fold(1u64, |acc, &n| acc.checked_mul(n))
        .ok_or_else(|| format!("`{key}` has shape {:?}: its size overflows", d.shape))?;
    let bytes = elems
        .checked_mul(d.elem_bytes)
        .ok_or_else(|| format!("`{key}` has shape {:?}: its size overflows", d.shape))?;
    if bytes > MAX_BYTES {
        return Err(format!(
            "`{key}` has shape {:?}: {bytes} bytes, more than the {MAX_BYTES} read whole",
            d.shape
        ));
    }
    let allowed = d
        .storage_bytes
        .saturating_mul(MAX_INFLATION)
        .max(FLOOR_BYTES);
    if bytes > allowed {
        return Err(format!(
            "`{key}` has shape {:?}: {bytes} bytes from {} bytes in the file (more than {MAX_INFLATION}× inflation)",
            d.shape, d.storage_bytes
        ));
    }
    usize::try_from(bytes).map_err(|_| format!("`{key}`: {bytes} bytes do not fit in memory"))
}

/// Longest JPEG row of a PH2D image dataset.
pub const MAX_JPEG_ROW: u64 = 16 << 20;

/// The PH2D processed layout's sizes, once its shape rules hold.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Ph2dShapes {
    /// Frames (rows of `action`, `observation.state` and each image dataset).
    pub frames: usize,
    /// Row length of `observation.image.left` / `.right`, where present.
    pub image_row_len: [Option<usize>; 2],
}

/// The shape rules of a PH2D processed file: `action` and `observation.state` float32
/// `(N, width)` with the same `N > 0`, each image dataset `(N, row)` of bytes with
/// `row ≤` [`MAX_JPEG_ROW`], and every dataset within [`read_bytes`]' bounds.
pub fn ph2d_shapes(
    action: &DatasetInfo,
    state: &DatasetInfo,
    width: u64,
    images: [Option<&DatasetInfo>; 2],
) -> Result<Ph2dShapes, String> {
    let table = |key: &str, d: &DatasetInfo| -> Result<u64, String> {
        if d.shape.len() != 2 || d.shape[1] != width {
            return Err(format!(
                "`{key}` has shape {:?}, expected (N, {width})",
                d.shape
            ));
        }
        if d.elem_bytes != 4 {
            return Err(format!(
                "`{key}` is not float32 ({} bytes per value)",
                d.elem_bytes
            ));
        }
        read_bytes(key, d)?;
        Ok(d.shape[0])
    };
    let n = table("action", action)?;
    let ns = table("observation.state", state)?;
    if n != ns {
        return Err(format!(
            "`action` has {n} frames but `observation.state` has {ns}"
        ));
    }
    if n == 0 {
        return Err("no frames".into());
    }
    let keys = ["observation.image.left", "observation.image.right"];
    let mut image_row_len = [None, None];
    for (k, d) in images.iter().enumerate() {
        let Some(d) = d else { continue };
        let key = keys[k];
        if d.shape.len() != 2 || d.shape[0] != n {
            return Err(format!(
                "`{key}` has shape {:?}, expected ({n}, row length)",
                d.shape
            ));
        }
        if d.elem_bytes != 1 {
            return Err(format!(
                "`{key}` is not bytes ({} bytes per value)",
                d.elem_bytes
            ));
        }
        if d.shape[1] > MAX_JPEG_ROW {
            return Err(format!(
                "`{key}`: rows of {} bytes are not plausible JPEGs",
                d.shape[1]
            ));
        }
        read_bytes(key, d)?;
        image_row_len[k] = Some(d.shape[1] as usize);
    }
    Ok(Ph2dShapes {
        frames: n as usize,
        image_row_len,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(shape: &[u64], elem: u64, storage: u64) -> DatasetInfo {
        DatasetInfo {
            shape: shape.to_vec(),
            elem_bytes: elem,
            storage_bytes: storage,
        }
    }

    #[test]
    fn sizes_from_the_header_are_checked_before_reading() {
        // A real table: stored as it is read.
        assert_eq!(read_bytes("a", &info(&[300, 128], 4, 153_600)), Ok(153_600));
        // Compressed within the bound; small fill-value datasets under the floor.
        assert!(read_bytes("a", &info(&[300, 128], 4, 200)).is_ok());
        // A sparse 4 TiB table in a file of kilobytes.
        let e = read_bytes("action", &info(&[1 << 33, 128], 4, 0)).unwrap_err();
        assert!(e.contains("more than"), "{e}");
        let e = read_bytes("action", &info(&[1 << 20, 128], 4, 0)).unwrap_err();
        assert!(e.contains("inflation"), "{e}");
        // Dimensions whose product overflows u64.
        let e = read_bytes("x", &info(&[u64::MAX, 3], 1, u64::MAX)).unwrap_err();
        assert!(e.contains("overflows"), "{e}");
        let e = read_bytes("x", &info(&[1 << 62], 8, u64::MAX)).unwrap_err();
        assert!(e.contains("overflows"), "{e}");
    }

    #[test]
    fn ph2d_rules_name_the_dataset() {
        let t = info(&[6, 128], 4, 3072);
        let img = info(&[6, 3000], 1, 18_000);
        let s = ph2d_shapes(&t, &t, 128, [Some(&img), None]).unwrap();
        assert_eq!(s.frames, 6);
        assert_eq!(s.image_row_len, [Some(3000), None]);
        let e = ph2d_shapes(&info(&[6, 127], 4, 3048), &t, 128, [None, None]).unwrap_err();
        assert_eq!(e, "`action` has shape [6, 127], expected (N, 128)");
        let e = ph2d_shapes(&t, &info(&[5, 128], 4, 2560), 128, [None, None]).unwrap_err();
        assert_eq!(e, "`action` has 6 frames but `observation.state` has 5");
        let huge = info(&[6, MAX_JPEG_ROW + 1], 1, 0);
        let e = ph2d_shapes(&t, &t, 128, [None, Some(&huge)]).unwrap_err();
        assert!(e.contains("not plausible JPEGs"), "{e}");
        let sparse = info(&[6, 4 << 20], 1, 0);
        let e = ph2d_shapes(&t, &t, 128, [Some(&sparse), None]).unwrap_err();
        assert!(
            e.contains("observation.image.left") && e.contains("inflation"),
            "{e}"
        );
    }
}
