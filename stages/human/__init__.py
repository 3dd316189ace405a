"""init-human: body fit to 2D keypoints + silhouette, Gaussians coloured from the image (paper §3.2)."""
