# The `can` with dark grey caps in front of a backdrop of nearly the same grey: a hard case for
# silhouettes by background subtraction (docs/pipeline.md, silhouettes). load_scene("can-dark").
name: can-dark
description: "The can with dark grey plastic caps (albedo 0.06) before a grey backdrop of the same
  level: under grazing light the caps are within a few levels of the backdrop in every channel."
shape: {kind: cylinder, radius: 33.0, height: 120.0, segments: 128, cap_material: 1}
materials:
  - name: handmade-paper
    albedo: {source: "skimage:coffee", low: 0.05, high: 0.85}
    specular:
      strength: 0.2
      exponent_u: 150.0
      exponent_v: 30.0
      shininess: {source: "skimage:brick", gray: true, tiles: [2.0, 1.0]}
      min_shininess: 0.15
    height:
      map: {source: "skimage:gravel", gray: true, tiles: [2.0, 1.0], resolution: 128}
      depth: 1.5
      softness: 0.2
  - name: dark-plastic
    albedo: {source: constant, value: [0.06, 0.06, 0.065]}
    specular: {strength: 0.08, exponent_u: 60.0, exponent_v: 60.0}
platform: {disc_radius: 24.0, disc_thickness: 4.0, post_radius: 6.0, post_length: 200.0}
backdrop: [0.055, 0.055, 0.06]
camera: {exposure_ms: 40.0}
