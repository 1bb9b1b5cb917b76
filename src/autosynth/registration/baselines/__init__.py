"""Classical registration baselines: ICP / FGR / RANSAC through Open3D (`classical`),
TEASER++ (`teaser`), Super4PCS (`super4pcs`), PPF voting (`ppf`, and OpenCV's as
`ppf_opencv`), and the point-cloud kernels they share (`features`: FPFH, normals, ICP,
Kabsch, diameter)."""
