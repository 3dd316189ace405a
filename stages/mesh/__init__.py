"""`tehor to-mesh`: contact-consistent coloured meshes from the optimized Gaussians (paper section 3.4)."""
