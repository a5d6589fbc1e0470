<?xml version="1.0" encoding="utf-8"?>
<!--
  cornell-box-spheres: Jensen's classic. The Cornell box of cornell-box.xml
  without its boxes, with a chrome sphere (conductor, Cr) at the back left and
  a glass sphere (dielectric, int_ior 1.5) at the front right. The default
  demo scene.
  Tests: caustics (the bright focus under the glass sphere on the floor and
  light reflected by the chrome sphere onto the walls), glass and mirror seen
  directly, and diffuse interreflection.
  Photon mapping wins on the caustics (light-specular-diffuse-eye paths): a
  path tracer finds them only when a diffuse BSDF sample happens to pass
  through the sphere and hit the light, which is noisy.
  Parameters: res (width = height), spp, integrator, max_depth (64 is
  effectively unlimited: light trapped in glass survives Russian roulette
  with probability 0.95 per bounce).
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

    <!-- Light: 0.46 x 0.38 rectangle just below the ceiling, facing down -->
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale value="0.23, 0.19, 0.19"/>
            <rotate x="1" angle="90"/>
            <translate value="0, 0.99, 0.01"/>
        </transform>
        <ref id="white"/>
        <emitter type="area">
            <rgb name="radiance" value="18.387, 13.9873, 6.75357"/>
        </emitter>
    </shape>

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

    <!-- Spheres of radius 0.3, resting (1 mm above) on the floor -->
    <shape type="sphere" id="chrome-sphere">
        <point name="center" value="-0.42, -0.699, -0.35"/>
        <float name="radius" value="0.3"/>
        <bsdf type="conductor">
            <string name="material" value="Cr"/>
        </bsdf>
    </shape>
    <shape type="sphere" id="glass-sphere">
        <point name="center" value="0.42, -0.699, 0.32"/>
        <float name="radius" value="0.3"/>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
        </bsdf>
    </shape>
</scene>
