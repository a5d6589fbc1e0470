<?xml version="1.0" encoding="utf-8"?>
<!--
  glossy: rough gold spheres (roughconductor, Au, GGX) floating at the back
  and rough blue plastic spheres (roughplastic, GGX, int_ior 1.5) on the
  floor, each row at roughness alpha 0.05, 0.15 and 0.4, in the Cornell room
  of cornell-box.xml (with its ceiling light, no boxes).
  Tests: glossy BSDF evaluation and sampling in both transport directions,
  and glossy-to-diffuse caustics (the gold spheres throw reflected light onto
  the floor and walls).
  Photon mapping wins on the glossy caustics of the low-roughness spheres
  (nearly specular, so a path tracer's diffuse bounce rarely lands in their
  lobe and on the light); it loses on the glossy spheres seen directly, which
  a path tracer's next-event estimation renders well and a photon map blurs.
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

    <!-- Back row, floating: rough gold (roughconductor, GGX), alpha 0.05, 0.15, 0.4 -->
    <shape type="sphere" id="gold-0.05">
        <point name="center" value="-0.58, -0.15, -0.4"/>
        <float name="radius" value="0.24"/>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.05"/>
        </bsdf>
    </shape>
    <shape type="sphere" id="gold-0.15">
        <point name="center" value="0, -0.15, -0.4"/>
        <float name="radius" value="0.24"/>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.15"/>
        </bsdf>
    </shape>
    <shape type="sphere" id="gold-0.4">
        <point name="center" value="0.58, -0.15, -0.4"/>
        <float name="radius" value="0.24"/>
        <bsdf type="roughconductor">
            <string name="material" value="Au"/>
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.4"/>
        </bsdf>
    </shape>

    <!-- Front row, on the floor: rough blue plastic (roughplastic, GGX), alpha 0.05, 0.15, 0.4 -->
    <shape type="sphere" id="plastic-0.05">
        <point name="center" value="-0.55, -0.779, 0.35"/>
        <float name="radius" value="0.22"/>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.05"/>
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
            <rgb name="diffuse_reflectance" value="0.1, 0.2, 0.6"/>
        </bsdf>
    </shape>
    <shape type="sphere" id="plastic-0.15">
        <point name="center" value="0, -0.779, 0.35"/>
        <float name="radius" value="0.22"/>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.15"/>
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
            <rgb name="diffuse_reflectance" value="0.1, 0.2, 0.6"/>
        </bsdf>
    </shape>
    <shape type="sphere" id="plastic-0.4">
        <point name="center" value="0.55, -0.779, 0.35"/>
        <float name="radius" value="0.22"/>
        <bsdf type="roughplastic">
            <string name="distribution" value="ggx"/>
            <float name="alpha" value="0.4"/>
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
            <rgb name="diffuse_reflectance" value="0.1, 0.2, 0.6"/>
        </bsdf>
    </shape>
</scene>
