//! Helpers shared by the binary's integration tests.

/// The element names of `svg` in document order, if it is well-formed XML.
pub fn check_well_formed(svg: &str) -> Result<Vec<String>, roxmltree::Error> {
    let doc = roxmltree::Document::parse(svg)?;
    Ok(doc
        .descendants()
        .filter(|n| n.is_element())
        .map(|n| n.tag_name().name().to_owned())
        .collect())
}
