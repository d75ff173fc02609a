# The `can` made of materials whose BSDFs none of the pipeline's fitted models contains: a GGX rough
# plastic body over a texture photograph, a rough gold band (Mitsuba's tabulated Au) and grey plastic
# caps. Render it with Mitsuba (the materials' `mitsuba` BSDFs):
#   lightdome sim truth --scene can-ggx --pose 30,0,0,30 --renderer mitsuba -o can-ggx.png
# The ray caster cannot evaluate Mitsuba BSDFs: it renders the materials' ordinary fields, an
# approximation (Ashikhmin–Shirley lobes of similar width, no gold band). docs/simulation.md.
name: can-ggx
description: "The can with a GGX rough plastic body over a photograph, a rough gold band and grey caps
  (Mitsuba BSDFs; the ray caster renders an Ashikhmin-Shirley approximation without the band)."
shape: {kind: cylinder, radius: 33.0, height: 120.0, segments: 128, cap_material: 1}
materials:
  - name: ggx-plastic-and-gold
    # the ray caster's approximation: the photograph with a Phong-width lobe like GGX α = 0.15
    albedo: {source: "skimage:coffee", low: 0.05, high: 0.85}
    specular: {strength: 0.04, exponent_u: 87.0, exponent_v: 87.0}
    mitsuba:
      type: blendbsdf
      weight_map: {source: can-ggx-band.png}   # 1 on the band (38–52 % of the height), 0 elsewhere
      bsdfs:
        - type: roughplastic
          params: {distribution: ggx, alpha: 0.15, int_ior: 1.5, nonlinear: false}
          reflectance: {source: "skimage:coffee", low: 0.05, high: 0.85}
        - type: roughconductor
          params: {distribution: ggx, material: Au, alpha: 0.25}
  - name: grey-plastic
    albedo: {source: constant, value: [0.35, 0.35, 0.36]}
    specular: {strength: 0.04, exponent_u: 20.0, exponent_v: 20.0}
    mitsuba:
      type: roughplastic
      params: {distribution: ggx, alpha: 0.3, diffuse_reflectance: [0.35, 0.35, 0.36], int_ior: 1.5}
platform: {disc_radius: 24.0, disc_thickness: 4.0, post_radius: 6.0, post_length: 200.0}
camera: {exposure_ms: 40.0}
