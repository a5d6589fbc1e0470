<?xml version="1.0" encoding="utf-8"?>
<!--
  caustic-area: caustic-point.xml with the point light replaced by a small
  square area light (0.3 x 0.3, facing down, radiance 222, so its intensity
  along the normal, L A = 20, matches the point light's).
  Tests: the caustic L S S D E from an area light: soft-edged but still
  concentrated; the glass seen directly.
  Photon mapping wins on the caustic: a path tracer converges there only
  through BSDF samples that refract through the sphere onto the small light,
  so its caustic is noisy; the floor outside the caustic is easy for both.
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

    <!-- Light: 0.3 x 0.3 at (-1, 3, 0), facing down -->
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale value="0.15"/>
            <rotate x="1" angle="90"/>
            <translate value="-1, 3, 0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0, 0, 0"/>
        </bsdf>
        <emitter type="area">
            <rgb name="radiance" value="222.2, 222.2, 222.2"/>
        </emitter>
    </shape>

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
