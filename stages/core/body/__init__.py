"""Body models (Anny default, SMPL-X with user files) and the body-part vocabulary."""
