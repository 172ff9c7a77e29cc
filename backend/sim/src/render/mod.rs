//! Offscreen stereo rendering with wgpu (Vulkan: Mesa lavapipe on CPU machines, the real driver
//! where there is a GPU). Both eyes go into one side-by-side target in one submission, with a
//! second target that receives every pixel's object id; one readback returns both.

pub mod mesh;

use image::RgbImage;
use nalgebra::{Matrix4, Vector3};
use wgpu::util::DeviceExt;

use crate::scene::{Appearance, Eye, Material};
use crate::world::World;
use mesh::{Detail, Mesh, OBJECT_BOWEL, OBJECT_FAT, VERTEX_BYTES};

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(
        "no Vulkan adapter: {0} (on a CPU machine install mesa-vulkan-drivers and libvulkan1; scripts/setup does)"
    )]
    NoAdapter(String),
    #[error("cannot open the GPU device: {0}")]
    Device(String),
    #[error("image size {width}x{height} is not supported (each side 8..=2048 px)")]
    InvalidSize { width: u32, height: u32 },
    #[error("the GPU rejected the work: {0}")]
    Gpu(String),
    #[error("reading the frame back failed: {0}")]
    Readback(String),
}

/// One rendered stereo pair with its ID buffers (row-major, `width * height` each).
#[derive(Debug, Clone)]
pub struct StereoFrame {
    pub left: RgbImage,
    pub right: RgbImage,
    pub ids_left: Vec<u32>,
    pub ids_right: Vec<u32>,
}

impl StereoFrame {
    /// Left and right side by side, as `surgmoe sim render` writes it.
    pub fn side_by_side(&self) -> RgbImage {
        let (w, h) = self.left.dimensions();
        let mut out = RgbImage::new(2 * w, h);
        for (x, y, p) in self.left.enumerate_pixels() {
            out.put_pixel(x, y, *p);
        }
        for (x, y, p) in self.right.enumerate_pixels() {
            out.put_pixel(x + w, y, *p);
        }
        out
    }

    /// Share of the left image showing the object (low 8 bits of the id).
    pub fn coverage(&self, object: u32) -> f64 {
        let hits = self
            .ids_left
            .iter()
            .filter(|&&id| id & 0xff == object)
            .count();
        hits as f64 / self.ids_left.len().max(1) as f64
    }
}

const COLOUR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const ID_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
const EYE_UNIFORM_BYTES: u64 = 160;
const MATERIALS: usize = 5;

/// Side of the baked tissue pattern, texels; it tiles, with 16 noise cells per side.
const PATTERN_SIZE: usize = 256;

/// The tileable tissue pattern: r = three-octave value noise, g = thin vessel ridges.
fn tissue_pattern() -> Vec<u8> {
    let lattice = |period: usize, salt: u64| {
        let mut rng = surgmoe_shared::rng::Rng::new(0x7155_0E00 + salt);
        (0..period * period)
            .map(|_| rng.uniform())
            .collect::<Vec<f64>>()
    };
    let octave = |values: &[f64], period: usize, x: f64, y: f64| {
        // x, y in [0, 1): periodic bilinear value noise with smoothstep weights.
        let (fx, fy) = (x * period as f64, y * period as f64);
        let (ix, iy) = (fx.floor() as usize, fy.floor() as usize);
        let (tx, ty) = (fx - fx.floor(), fy - fy.floor());
        let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
        let v = |i: usize, j: usize| values[(j % period) * period + (i % period)];
        let top = v(ix, iy) * (1.0 - sx) + v(ix + 1, iy) * sx;
        let bottom = v(ix, iy + 1) * (1.0 - sx) + v(ix + 1, iy + 1) * sx;
        top * (1.0 - sy) + bottom * sy
    };
    let octaves = [
        (16, lattice(16, 1), 0.55),
        (32, lattice(32, 2), 0.3),
        (64, lattice(64, 3), 0.15),
    ];
    let vessels = lattice(8, 4);
    let mut out = Vec::with_capacity(PATTERN_SIZE * PATTERN_SIZE * 2);
    for y in 0..PATTERN_SIZE {
        for x in 0..PATTERN_SIZE {
            let (u, v) = (
                x as f64 / PATTERN_SIZE as f64,
                y as f64 / PATTERN_SIZE as f64,
            );
            let noise: f64 = octaves
                .iter()
                .map(|(p, values, w)| w * octave(values, *p, u, v))
                .sum();
            let ridge = 1.0 - (2.0 * octave(&vessels, 8, u, v) - 1.0).abs();
            let vessel = ((ridge - 0.93) / 0.05).clamp(0.0, 1.0);
            out.push((noise * 255.0).round() as u8);
            out.push((vessel * 255.0).round() as u8);
        }
    }
    out
}

fn padded_row(bytes: u32) -> u32 {
    bytes.div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT
}

/// Renders the phantom's stereo endoscope view.
#[derive(Debug)]
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::RenderPipeline,
    eye_buffers: [wgpu::Buffer; 2],
    material_buffer: wgpu::Buffer,
    bind_groups: [wgpu::BindGroup; 2],
    colour: wgpu::Texture,
    ids: wgpu::Texture,
    depth_view: wgpu::TextureView,
    colour_readback: wgpu::Buffer,
    id_readback: wgpu::Buffer,
    bed_vertices: wgpu::Buffer,
    bed_indices: wgpu::Buffer,
    bed_index_count: u32,
    dynamic_vertices: Option<(wgpu::Buffer, u64)>,
    dynamic_indices: Option<(wgpu::Buffer, u64)>,
    width: u32,
    height: u32,
    detail: Detail,
    adapter: String,
}

fn vertex_bytes(mesh: &Mesh) -> Vec<u8> {
    let mut out = Vec::with_capacity(mesh.vertices.len() * VERTEX_BYTES);
    for v in &mesh.vertices {
        v.write(&mut out);
    }
    out
}

fn index_bytes(mesh: &Mesh) -> Vec<u8> {
    mesh.indices.iter().flat_map(|i| i.to_le_bytes()).collect()
}

fn push_vec4(out: &mut Vec<u8>, v: [f64; 4]) {
    for x in v {
        out.extend_from_slice(&(x as f32).to_le_bytes());
    }
}

fn material_bytes(m: &Material, pattern: f64, out: &mut Vec<u8>) {
    push_vec4(out, [m.albedo[0], m.albedo[1], m.albedo[2], m.specular]);
    push_vec4(
        out,
        [m.secondary[0], m.secondary[1], m.secondary[2], m.shininess],
    );
    push_vec4(out, [m.texture_per_m, pattern, 0.0, 0.0]);
}

/// Perspective projection of the OpenCV camera frame (x right, y down, z forward) to wgpu clip
/// space (y up, depth in 0..1).
fn projection(hfov_rad: f64, aspect: f64, near: f64, far: f64) -> Matrix4<f64> {
    let fx = 1.0 / (0.5 * hfov_rad).tan();
    let fy = fx * aspect;
    let a = far / (far - near);
    Matrix4::new(
        fx,
        0.0,
        0.0,
        0.0, //
        0.0,
        -fy,
        0.0,
        0.0, //
        0.0,
        0.0,
        a,
        -a * near, //
        0.0,
        0.0,
        1.0,
        0.0,
    )
}

impl Renderer {
    /// Opens the first Vulkan adapter and builds targets for `width` x `height` per eye.
    pub fn new(width: u32, height: u32) -> Result<Renderer, RenderError> {
        if !(8..=2048).contains(&width) || !(8..=2048).contains(&height) {
            return Err(RenderError::InvalidSize { width, height });
        }
        let mut descriptor = wgpu::InstanceDescriptor::new_without_display_handle();
        descriptor.backends = wgpu::Backends::VULKAN;
        let instance = wgpu::Instance::new(descriptor);
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| RenderError::NoAdapter(e.to_string()))?;
        let adapter_name = adapter.get_info().name;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("surgmoe endoscope"),
            required_features: wgpu::Features::empty(),
            required_limits: wgpu::Limits::downlevel_defaults(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| RenderError::Device(e.to_string()))?;

        let creation = [
            device.push_error_scope(wgpu::ErrorFilter::Validation),
            device.push_error_scope(wgpu::ErrorFilter::OutOfMemory),
        ];
        let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("endoscope.wgsl"),
            source: wgpu::ShaderSource::Wgsl(include_str!("endoscope.wgsl").into()),
        });
        let uniform_entry = |binding| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("eye, materials, tissue pattern"),
            entries: &[
                uniform_entry(0),
                uniform_entry(1),
                wgpu::BindGroupLayoutEntry {
                    binding: 2,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 3,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let pattern = device.create_texture_with_data(
            &queue,
            &wgpu::TextureDescriptor {
                label: Some("tissue pattern"),
                size: wgpu::Extent3d {
                    width: PATTERN_SIZE as u32,
                    height: PATTERN_SIZE as u32,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::Rg8Unorm,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            },
            wgpu::util::TextureDataOrder::LayerMajor,
            &tissue_pattern(),
        );
        let pattern_view = pattern.create_view(&wgpu::TextureViewDescriptor::default());
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("tissue pattern"),
            address_mode_u: wgpu::AddressMode::Repeat,
            address_mode_v: wgpu::AddressMode::Repeat,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..wgpu::SamplerDescriptor::default()
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("endoscope"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let attributes = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x2, 3 => Uint32, 4 => Uint32];
        let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("endoscope"),
            layout: Some(&pipeline_layout),
            vertex: wgpu::VertexState {
                module: &shader,
                entry_point: Some("vs_main"),
                compilation_options: wgpu::PipelineCompilationOptions::default(),
                buffers: &[Some(wgpu::VertexBufferLayout {
                    array_stride: VERTEX_BYTES as u64,
                    step_mode: wgpu::VertexStepMode::Vertex,
                    attributes: &attributes,
                })],
            },
            primitive: wgpu::PrimitiveState {
                topology: wgpu::PrimitiveTopology::TriangleList,
                cull_mode: None,
                ..wgpu::PrimitiveState::default()
            },
            depth_stencil: Some(wgpu::DepthStencilState {
                format: DEPTH_FORMAT,
                depth_write_enabled: Some(true),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: wgpu::StencilState::default(),
                bias: wgpu::DepthBiasState::default(),
            }),
            multisample: wgpu::MultisampleState::default(),
            fragment: Some(wgpu::FragmentState {
                module: &shader,
                entry_point: Some("fs_main"),
                compilation_options: wgpu::PipelineCompilationOptions::default(),
                targets: &[
                    Some(wgpu::ColorTargetState {
                        format: COLOUR_FORMAT,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    }),
                    Some(wgpu::ColorTargetState {
                        format: ID_FORMAT,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    }),
                ],
            }),
            multiview_mask: None,
            cache: None,
        });

        let uniform = |label| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: EYE_UNIFORM_BYTES,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        };
        let eye_buffers = [uniform("left eye"), uniform("right eye")];
        let material_buffer = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("materials"),
            size: (MATERIALS * 48) as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bind_group = |eye: &wgpu::Buffer| {
            device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("eye"),
                layout: &layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: eye.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: material_buffer.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: wgpu::BindingResource::TextureView(&pattern_view),
                    },
                    wgpu::BindGroupEntry {
                        binding: 3,
                        resource: wgpu::BindingResource::Sampler(&sampler),
                    },
                ],
            })
        };
        let bind_groups = [bind_group(&eye_buffers[0]), bind_group(&eye_buffers[1])];

        let target = |label, format| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size: wgpu::Extent3d {
                    width: 2 * width,
                    height,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                view_formats: &[],
            })
        };
        let colour = target("colour", COLOUR_FORMAT);
        let ids = target("ids", ID_FORMAT);
        let depth_view =
            target("depth", DEPTH_FORMAT).create_view(&wgpu::TextureViewDescriptor::default());
        let readback = |label| {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: u64::from(padded_row(2 * width * 4) * height),
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        };
        let detail = Detail::for_width(width);
        let mut bed = Mesh::default();
        bed.bed(detail);
        let bed_vertices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("bed vertices"),
            contents: &vertex_bytes(&bed),
            usage: wgpu::BufferUsages::VERTEX,
        });
        let bed_indices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("bed indices"),
            contents: &index_bytes(&bed),
            usage: wgpu::BufferUsages::INDEX,
        });
        Self::pop_scopes(creation)?;
        Ok(Renderer {
            colour_readback: readback("colour readback"),
            id_readback: readback("id readback"),
            device,
            queue,
            pipeline,
            eye_buffers,
            material_buffer,
            bind_groups,
            colour,
            ids,
            depth_view,
            bed_vertices,
            bed_indices,
            bed_index_count: bed.indices.len() as u32,
            dynamic_vertices: None,
            dynamic_indices: None,
            width,
            height,
            detail,
            adapter: adapter_name,
        })
    }

    /// The adapter in use (e.g. "llvmpipe (LLVM 15.0.6, 256 bits)").
    pub fn adapter_name(&self) -> &str {
        &self.adapter
    }

    pub fn size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Writes `bytes` into the buffer in `slot`, growing it (to a power of two) when too small.
    /// Vertices (40 bytes) and indices (4 bytes) always meet wgpu's 4-byte copy alignment.
    fn upload(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        slot: &mut Option<(wgpu::Buffer, u64)>,
        bytes: &[u8],
        usage: wgpu::BufferUsages,
    ) {
        let needed = (bytes.len() as u64).max(wgpu::COPY_BUFFER_ALIGNMENT);
        if slot.as_ref().is_none_or(|(_, capacity)| *capacity < needed) {
            let capacity = needed.next_power_of_two();
            let buffer = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("dynamic geometry"),
                size: capacity,
                usage: usage | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            *slot = Some((buffer, capacity));
        }
        if let Some((buffer, _)) = slot
            && !bytes.is_empty()
        {
            queue.write_buffer(buffer, 0, bytes);
        }
    }

    fn eye_uniform(&self, world: &World, eye: Eye) -> Vec<u8> {
        let spec = &world.spec;
        let camera = spec.camera.world_from_eye(eye);
        let aspect = f64::from(self.width) / f64::from(self.height);
        let view_proj = projection(spec.camera.hfov_rad, aspect, 0.004, 1.0)
            * camera.inverse().to_homogeneous();
        let mut out = Vec::with_capacity(EYE_UNIFORM_BYTES as usize);
        // WGSL matrices are column-major.
        for value in view_proj.as_slice() {
            out.extend_from_slice(&(*value as f32).to_le_bytes());
        }
        let eye_position = camera.translation.vector;
        let light = spec.camera.eye.coords;
        let axis: Vector3<f64> = (spec.camera.look_at - spec.camera.eye).normalize();
        let l = &spec.lighting;
        let (index, x0) = match eye {
            Eye::Left => (0u64, 0.0),
            Eye::Right => (1, f64::from(self.width)),
        };
        let seed =
            ((spec.seed.wrapping_mul(131) + world.frame as u64 * 2 + index) % (1 << 20)) as f64;
        push_vec4(
            &mut out,
            [eye_position.x, eye_position.y, eye_position.z, 0.0],
        );
        push_vec4(&mut out, [light.x, light.y, light.z, l.intensity]);
        push_vec4(&mut out, [axis.x, axis.y, axis.z, l.spot_exponent]);
        push_vec4(&mut out, [l.tint[0], l.tint[1], l.tint[2], l.ambient]);
        push_vec4(&mut out, [l.vignetting, l.noise_sigma, seed, 1.0]);
        push_vec4(
            &mut out,
            [x0, 0.0, f64::from(self.width), f64::from(self.height)],
        );
        out
    }

    /// Renders the world as the endoscope sees it now.
    pub fn render(&mut self, world: &World) -> Result<StereoFrame, RenderError> {
        // Errors become this frame's error instead of wgpu's default panic.
        let scopes = self.error_scopes();
        let frame = self.render_frame(world);
        let scoped = Self::pop_scopes(scopes);
        let frame = frame?;
        scoped.map(|()| frame)
    }

    fn error_scopes(&self) -> [wgpu::ErrorScopeGuard; 2] {
        [
            self.device.push_error_scope(wgpu::ErrorFilter::Validation),
            self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory),
        ]
    }

    fn pop_scopes(scopes: [wgpu::ErrorScopeGuard; 2]) -> Result<(), RenderError> {
        let [validation, memory] = scopes;
        let errors = [
            pollster::block_on(memory.pop()),
            pollster::block_on(validation.pop()),
        ];
        match errors.into_iter().flatten().next() {
            Some(error) => Err(RenderError::Gpu(error.to_string())),
            None => Ok(()),
        }
    }

    fn render_frame(&mut self, world: &World) -> Result<StereoFrame, RenderError> {
        let appearance = &world.spec.appearance;
        let mut materials = Vec::with_capacity(MATERIALS * 48);
        material_bytes(&appearance.bed, 0.0, &mut materials);
        material_bytes(&appearance.bowel, 1.0, &mut materials);
        material_bytes(&Appearance::SHAFT, 2.0, &mut materials);
        material_bytes(&Appearance::JAW, 2.0, &mut materials);
        material_bytes(&appearance.fat, 0.0, &mut materials);
        self.queue
            .write_buffer(&self.material_buffer, 0, &materials);
        for (buffer, eye) in self.eye_buffers.iter().zip([Eye::Left, Eye::Right]) {
            self.queue
                .write_buffer(buffer, 0, &self.eye_uniform(world, eye));
        }
        let mesh = Mesh::dynamic(world, self.detail);
        Self::upload(
            &self.device,
            &self.queue,
            &mut self.dynamic_vertices,
            &vertex_bytes(&mesh),
            wgpu::BufferUsages::VERTEX,
        );
        Self::upload(
            &self.device,
            &self.queue,
            &mut self.dynamic_indices,
            &index_bytes(&mesh),
            wgpu::BufferUsages::INDEX,
        );

        let colour_view = self
            .colour
            .create_view(&wgpu::TextureViewDescriptor::default());
        let id_view = self
            .ids
            .create_view(&wgpu::TextureViewDescriptor::default());
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("frame"),
            });
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("stereo"),
                color_attachments: &[
                    Some(wgpu::RenderPassColorAttachment {
                        view: &colour_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color {
                                r: 0.01,
                                g: 0.005,
                                b: 0.005,
                                a: 1.0,
                            }),
                            store: wgpu::StoreOp::Store,
                        },
                    }),
                    Some(wgpu::RenderPassColorAttachment {
                        view: &id_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                            store: wgpu::StoreOp::Store,
                        },
                    }),
                ],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &self.depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(&self.pipeline);
            for (eye, bind_group) in self.bind_groups.iter().enumerate() {
                let x = (eye as u32 * self.width) as f32;
                pass.set_viewport(x, 0.0, self.width as f32, self.height as f32, 0.0, 1.0);
                pass.set_bind_group(0, bind_group, &[]);
                pass.set_vertex_buffer(0, self.bed_vertices.slice(..));
                pass.set_index_buffer(self.bed_indices.slice(..), wgpu::IndexFormat::Uint32);
                pass.draw_indexed(0..self.bed_index_count, 0, 0..1);
                if let (Some((v, _)), Some((i, _))) =
                    (&self.dynamic_vertices, &self.dynamic_indices)
                {
                    pass.set_vertex_buffer(0, v.slice(..));
                    pass.set_index_buffer(i.slice(..), wgpu::IndexFormat::Uint32);
                    pass.draw_indexed(0..mesh.indices.len() as u32, 0, 0..1);
                }
            }
        }
        let row = padded_row(2 * self.width * 4);
        for (texture, buffer) in [
            (&self.colour, &self.colour_readback),
            (&self.ids, &self.id_readback),
        ] {
            encoder.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(row),
                        rows_per_image: Some(self.height),
                    },
                },
                wgpu::Extent3d {
                    width: 2 * self.width,
                    height: self.height,
                    depth_or_array_layers: 1,
                },
            );
        }
        self.queue.submit([encoder.finish()]);
        for buffer in [&self.colour_readback, &self.id_readback] {
            buffer.slice(..).map_async(wgpu::MapMode::Read, |_| {});
        }
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        let frame = self.unpack(row);
        self.colour_readback.unmap();
        self.id_readback.unmap();
        frame
    }

    fn unpack(&self, row: u32) -> Result<StereoFrame, RenderError> {
        let (w, h) = (self.width as usize, self.height as usize);
        let mapped = |buffer: &wgpu::Buffer| {
            buffer
                .slice(..)
                .get_mapped_range()
                .map_err(|e| RenderError::Readback(e.to_string()))
        };
        let colour = mapped(&self.colour_readback)?;
        let ids = mapped(&self.id_readback)?;
        let mut left = RgbImage::new(self.width, self.height);
        let mut right = RgbImage::new(self.width, self.height);
        let mut ids_left = Vec::with_capacity(w * h);
        let mut ids_right = Vec::with_capacity(w * h);
        for y in 0..h {
            let colour_row = &colour[y * row as usize..];
            let id_row = &ids[y * row as usize..];
            for x in 0..2 * w {
                let px = &colour_row[x * 4..x * 4 + 3];
                let id = u32::from_le_bytes([
                    id_row[x * 4],
                    id_row[x * 4 + 1],
                    id_row[x * 4 + 2],
                    id_row[x * 4 + 3],
                ]);
                let pixel = image::Rgb([px[0], px[1], px[2]]);
                if x < w {
                    left.put_pixel(x as u32, y as u32, pixel);
                    ids_left.push(id);
                } else {
                    right.put_pixel((x - w) as u32, y as u32, pixel);
                    ids_right.push(id);
                }
            }
        }
        Ok(StereoFrame {
            left,
            right,
            ids_left,
            ids_right,
        })
    }
}

/// Share of the bowel hidden by fat in the left view: bowel pixels of a render without the fat
/// that show fat when it is there.
pub fn occluded_fraction(with_fat: &StereoFrame, without_fat: &StereoFrame) -> f64 {
    let bowel = |id: u32| id & 0xff == OBJECT_BOWEL;
    let visible_without = without_fat.ids_left.iter().filter(|&&id| bowel(id)).count();
    let hidden = without_fat
        .ids_left
        .iter()
        .zip(&with_fat.ids_left)
        .filter(|(a, b)| bowel(**a) && (**b & 0xff) == OBJECT_FAT)
        .count();
    hidden as f64 / visible_without.max(1) as f64
}
