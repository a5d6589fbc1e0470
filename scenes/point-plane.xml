<?xml version="1.0" encoding="utf-8"?>
<!--
  point-plane: analytic check. A point light of intensity I = 10 (all
  channels) at height h = 1 above the centre of a large (20 x 20) diffuse
  plane y = 0 of reflectance rho = 0.5, seen straight down by an orthographic
  camera covering [-2, 2] x [-2, 2] of the plane (pixel size 4 / res).
  Known answer: at a plane point at distance r from the foot of the light,
  d^2 = h^2 + r^2 and cos(theta) = h / d, so the irradiance is
  E = I cos(theta) / d^2 = I h / d^3 and the outgoing radiance is
  L = rho / pi * E (5 / pi = 1.59155 under the light). There is no other
  transport (one bounce; paths leaving the plane escape). A pixel's value is
  the mean of L over its square (box filter).
  Tests: photon flux normalisation and the density estimator's units
  (photon mapping converges to L up to the blur of its kernel radius);
  photon mapping has no advantage here.
  Parameters: res (width = height), spp, integrator, max_depth.
-->
<scene version="3.0.0">
    <default name="res" value="128"/>
    <default name="spp" value="16"/>
    <default name="integrator" value="photonmapper"/>
    <default name="max_depth" value="64"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <!-- Orthographic: the film spans [-1, 1]^2 in camera space, scaled to [-2, 2]^2 -->
    <sensor type="orthographic">
        <float name="near_clip" value="0.001"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <scale value="2, 2, 1"/>
            <lookat origin="0, 5, 0" target="0, 0, 0" up="0, 0, -1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <string name="pixel_format" value="rgb"/>
            <string name="component_format" value="float32"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="point">
        <point name="position" value="0, 1, 0"/>
        <rgb name="intensity" value="10, 10, 10"/>
    </emitter>

    <shape type="rectangle" id="plane">
        <transform name="to_world">
            <scale value="10"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.5, 0.5, 0.5"/>
        </bsdf>
    </shape>
</scene>
