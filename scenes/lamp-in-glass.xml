<?xml version="1.0" encoding="utf-8"?>
<!--
  lamp-in-glass: the only light is a small spherical lamp (radius 0.15,
  non-reflecting) inside a glass sphere (radius 0.3, int_ior 1.5, lamp offset
  0.06 below its centre), hanging in the middle of the diffuse Cornell room of
  cornell-box.xml (no ceiling light, no boxes).
  Tests: emission from a shape inside a dielectric; every illuminated point of
  the room is reached only through glass (L S S D ... E paths).
  Photon mapping wins everywhere: next-event estimation is blocked by the
  glass, so a path tracer lights the room only by BSDF samples that happen to
  refract onto the lamp, while photons leave the lamp through the glass for
  free.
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
        <float name="fov" value="39.3077"/>
        <float name="near_clip" value="0.001"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0, 0, 3.9" target="0, 0, 0" up="0, 1, 0"/>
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

    <!-- Room BSDFs (mitsuba.cornell_box() colours) -->
    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.885809, 0.698859, 0.666422"/>
    </bsdf>
    <bsdf type="diffuse" id="green">
        <rgb name="reflectance" value="0.105421, 0.37798, 0.076425"/>
    </bsdf>
    <bsdf type="diffuse" id="red">
        <rgb name="reflectance" value="0.570068, 0.0430135, 0.0443706"/>
    </bsdf>

    <!-- Walls of the 2 x 2 x 2 room, open towards the camera (+z) -->
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <translate value="0, -1, 0"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <rotate x="1" angle="90"/>
            <translate value="0, 1, 0"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back">
        <transform name="to_world">
            <translate value="0, 0, -1"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="green-wall">
        <transform name="to_world">
            <rotate y="1" angle="-90"/>
            <translate value="1, 0, 0"/>
        </transform>
        <ref id="green"/>
    </shape>
    <shape type="rectangle" id="red-wall">
        <transform name="to_world">
            <rotate y="1" angle="90"/>
            <translate value="-1, 0, 0"/>
        </transform>
        <ref id="red"/>
    </shape>

    <!-- Glass globe -->
    <shape type="sphere" id="globe">
        <point name="center" value="0, 0.1, 0"/>
        <float name="radius" value="0.3"/>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
        </bsdf>
    </shape>

    <!-- Lamp: radiance L on a sphere of radius r emits L pi 4 pi r^2, about
         0.89 L, comparable to the ceiling light of cornell-box.xml (10 W) -->
    <shape type="sphere" id="lamp">
        <point name="center" value="0, 0.04, 0"/>
        <float name="radius" value="0.15"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0, 0, 0"/>
        </bsdf>
        <emitter type="area">
            <rgb name="radiance" value="12, 9.6, 5.6"/>
        </emitter>
    </shape>
</scene>
