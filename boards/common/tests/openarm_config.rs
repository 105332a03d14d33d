//! The OpenArm built in code is the one in `configs/openarm.toml`, as `seam` loads it.

use std::path::Path;

use seam_board_common::openarm::openarm;
use seam_board_config_file::config_file::load;

#[test]
fn openarm_in_code_is_configs_openarm_toml() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/openarm.toml");
    let file = load(Some(&path)).unwrap();
    let code = openarm();
    // Field by field first, for a readable difference; then the whole.
    assert_eq!(code.buses(), file.buses());
    for (a, b) in code.joints().zip(file.joints()) {
        assert_eq!(a.group.name, b.group.name);
        assert_eq!(a.group.bus, b.group.bus);
        assert_eq!(a.joint, b.joint, "joint {}", b.joint.name);
    }
    assert_eq!(code.dof(), file.dof());
    assert_eq!(code, file);
}
