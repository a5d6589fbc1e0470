<?xml version="1.0" encoding="utf-8"?>
<!--
  caustic-point: a glass sphere (radius 0.5, int_ior 1.5) floating 0.3 above
  a grey diffuse floor, lit by a point light (intensity 20) up and to the
  left, so the caustic lands on the floor beside the sphere's shadow.
  Tests: the pure caustic L S S D E and its sharp focus; the glass seen
  directly (E S S D L).
  Photon mapping wins outright: a path tracer cannot render the caustic at
  all (the point light is hit by no BSDF sample, and next-event estimation is
  blocked by the glass). Mitsuba's `ptracer` renders the caustic but not the
  pixels that see the glass; caustic seen through the glass (L S S D S S E)
  is rendered by neither. See reference_renders/caustic-point.json.
  Parameters: res (width = height), spp, integrator, max_depth (64 is
  effectively unlimited).
-->
<scene version="3.0.0">
    <default name="res" value="128"/>
    <default name="spp" value="16"/>
    <default name="integrator" value="photonmapper"/>
    <default name="max_depth" value="64"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <string name="fov_axis" value="smaller"/>
        <float name="fov" value="40"/>
        <float name="near_clip" value="0.001"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0, 3.2, 4" target="0.35, 0.25, 0" up="0, 1, 0"/>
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
        <point name="position" value="-1, 3, 0"/>
        <rgb name="intensity" value="20, 20, 20"/>
    </emitter>

    <!-- Floor: 8 x 8, facing up -->
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="4"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.7, 0.7, 0.7"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="glass-sphere">
        <point name="center" value="0, 0.8, 0"/>
        <float name="radius" value="0.5"/>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
        </bsdf>
    </shape>
</scene>
