// Endoscope shading: one light at the scope tip (irradiance falls off as 1/d^2, cos^m spot),
// Lambert plus a narrow Blinn-Phong lobe for wet tissue, procedural tissue textures,
// vignetting, gamma and deterministic sensor noise. A second target receives the object id of
// every pixel (the ID buffer) for exact visibility and occlusion fractions.

struct Eye {
    view_proj: mat4x4<f32>,
    // xyz: eye position (world), w: unused
    eye_pos: vec4<f32>,
    // xyz: light position (scope tip), w: intensity
    light: vec4<f32>,
    // xyz: optical axis (world), w: spot exponent
    axis: vec4<f32>,
    // rgb: light tint, a: ambient
    tint: vec4<f32>,
    // x: vignetting, y: noise sigma, z: noise seed, w: exposure gain
    camera: vec4<f32>,
    // x, y: viewport origin (px), z, w: viewport size (px)
    viewport: vec4<f32>,
};

struct Material {
    // rgb: albedo, a: specular strength
    albedo: vec4<f32>,
    // rgb: secondary albedo, a: shininess
    secondary: vec4<f32>,
    // x: texture frequency (cycles/m), y: pattern (0 tissue, 1 vessels, 2 metal)
    texture: vec4<f32>,
};

@group(0) @binding(0) var<uniform> eye: Eye;
@group(0) @binding(1) var<uniform> materials: array<Material, 5>;

// One texture repeat spans this many texture cycles (the CPU bakes 16 lattice cells).
const PATTERN_SCALE: f32 = 0.0625;

struct VertexIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    // Surface coordinates in metres (bed and fat: world x, y; bowel: arc length, around).
    @location(2) uv: vec2<f32>,
    @location(3) material: u32,
    @location(4) object_id: u32,
};

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
    @location(3) @interpolate(flat) material: u32,
    @location(4) @interpolate(flat) object_id: u32,
};

@vertex
fn vs_main(v: VertexIn) -> VertexOut {
    var out: VertexOut;
    out.clip = eye.view_proj * vec4<f32>(v.position, 1.0);
    out.world = v.position;
    out.normal = v.normal;
    out.uv = v.uv;
    out.material = v.material;
    out.object_id = v.object_id;
    return out;
}

fn hash3(p: vec3<i32>) -> u32 {
    var h = u32(p.x) * 73856093u ^ u32(p.y) * 19349663u ^ u32(p.z) * 83492791u;
    h = (h ^ (h >> 13u)) * 1274126177u;
    return h ^ (h >> 16u);
}

// Tissue pattern baked once on the CPU (r: fractal noise, g: vessel ridges), tileable; the
// shader only mixes the material's colours with it.
@group(0) @binding(2) var pattern: texture_2d<f32>;
@group(0) @binding(3) var pattern_sampler: sampler;

fn albedo_at(m: Material, uv: vec2<f32>) -> vec3<f32> {
    let t = textureSample(pattern, pattern_sampler, uv * m.texture.x * PATTERN_SCALE);
    var colour = mix(m.albedo.rgb, m.secondary.rgb, smoothstep(0.3, 0.75, t.r));
    if (m.texture.y > 0.5 && m.texture.y < 1.5) {
        colour = mix(colour, m.secondary.rgb * 0.75, t.g);
    }
    return colour;
}

struct FragmentOut {
    @location(0) colour: vec4<f32>,
    @location(1) id: u32,
};

@fragment
fn fs_main(in: VertexOut) -> FragmentOut {
    let frag = in.clip;
    let m = materials[in.material];
    let view = normalize(eye.eye_pos.xyz - in.world);
    var n = normalize(in.normal);
    if (dot(n, view) < 0.0) {
        n = -n;
    }
    let to_light = eye.light.xyz - in.world;
    let d2 = dot(to_light, to_light);
    let l = to_light * inverseSqrt(d2);
    let spot = pow(max(dot(-l, eye.axis.xyz), 0.0), eye.axis.w);
    // 1/d^2 with a few millimetres of softening so the light never blows up at the lens.
    let irradiance = eye.light.w * spot * 0.02 / (d2 + 2.5e-5);
    let albedo = albedo_at(m, in.uv);
    let diffuse = albedo * max(dot(n, l), 0.0);
    let h = normalize(l + view);
    let specular = m.albedo.a * pow(max(dot(n, h), 0.0), m.secondary.a);
    var radiance = (diffuse + vec3<f32>(specular)) * irradiance * eye.tint.rgb + albedo * eye.tint.a;
    radiance = radiance * eye.camera.w;

    // Vignetting over the eye's own viewport.
    let uv = (frag.xy - eye.viewport.xy) / eye.viewport.zw * 2.0 - 1.0;
    let r2 = dot(uv, uv) * 0.5;
    radiance = radiance * (1.0 - eye.camera.x * r2);

    var colour = pow(clamp(radiance, vec3<f32>(0.0), vec3<f32>(1.0)), vec3<f32>(1.0 / 2.2));
    // Sensor noise: uniform with the requested standard deviation, fixed by pixel and seed.
    let bits = hash3(vec3<i32>(i32(frag.x), i32(frag.y), i32(eye.camera.z)));
    let noise = vec3<f32>(f32(bits & 0x3ffu), f32((bits >> 10u) & 0x3ffu), f32((bits >> 20u) & 0x3ffu)) / 1023.0 - 0.5;
    colour = clamp(colour + noise * (eye.camera.y * 3.4641), vec3<f32>(0.0), vec3<f32>(1.0));

    var out: FragmentOut;
    out.colour = vec4<f32>(colour, 1.0);
    out.id = in.object_id;
    return out;
}
