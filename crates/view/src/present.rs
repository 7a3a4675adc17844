//! The wgpu side: the rendered frame uploaded to a texture, drawn into the offscreen view
//! texture (exact texel copies at full quality, bilinear upscaling of reduced frames), read
//! back for screenshots, and drawn to a window's surface under the panel.
//!
//! wgpu gets its own Vulkan instance and device, created only after the render backend's ash
//! device exists (the server is prepared before the front end starts), so the two devices are
//! never created concurrently (the NVIDIA driver crashed when several were).

use crate::ViewError;

const SHADER: &str = r#"
@group(0) @binding(0) var src: texture_2d<f32>;
@group(0) @binding(1) var smp: sampler;

struct VOut {
    @builtin(position) pos: vec4<f32>,
    @location(0) uv: vec2<f32>,
};

// One triangle covering the target; uv (0, 0) at the top-left corner.
@vertex
fn vs(@builtin(vertex_index) i: u32) -> VOut {
    let uv = vec2<f32>(f32((i << 1u) & 2u), f32(i & 2u));
    var o: VOut;
    o.pos = vec4<f32>(uv.x * 2.0 - 1.0, 1.0 - uv.y * 2.0, 0.0, 1.0);
    o.uv = uv;
    return o;
}

// Same size: pixel (x, y) is texel (x, y), bit for bit.
@fragment
fn fs_load(v: VOut) -> @location(0) vec4<f32> {
    return textureLoad(src, vec2<i32>(floor(v.pos.xy)), 0);
}

@fragment
fn fs_sample(v: VOut) -> @location(0) vec4<f32> {
    return textureSampleLevel(src, smp, v.uv, 0.0);
}
"#;

/// The frame and view textures' format: the frame's bytes are already sRGB-encoded, so an
/// UNORM format carries them unchanged.
pub const VIEW_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;

pub struct Gpu {
    pub instance: wgpu::Instance,
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    /// The adapter in words (name, backend, type, driver).
    pub adapter_info: String,
}

impl Gpu {
    /// An adapter on `instance` (able to present to `surface` when given; the one named like
    /// `prefer`, the render backend's device, when there is one) and a device on it.
    pub fn new(
        instance: wgpu::Instance,
        surface: Option<&wgpu::Surface<'_>>,
        prefer: &str,
    ) -> Result<Gpu, ViewError> {
        let named = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN))
            .into_iter()
            .find(|a| {
                let name = a.get_info().name;
                !name.is_empty()
                    && prefer.starts_with(&name)
                    && surface.is_none_or(|s| a.is_surface_supported(s))
            });
        let adapter = match named {
            Some(a) => a,
            None => pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::HighPerformance,
                force_fallback_adapter: false,
                compatible_surface: surface,
                ..Default::default()
            }))
            .map_err(|e| ViewError::Wgpu(format!("no wgpu adapter: {e}")))?,
        };
        let i = adapter.get_info();
        let adapter_info = format!(
            "{} ({:?}, {:?}, {} {})",
            i.name, i.backend, i.device_type, i.driver, i.driver_info
        );
        tracing::info!("view: wgpu adapter {adapter_info}");
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("shellmarch view"),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|e| ViewError::Wgpu(format!("wgpu device on {adapter_info}: {e}")))?;
        Ok(Gpu {
            instance,
            adapter,
            device,
            queue,
            adapter_info,
        })
    }

    /// A Vulkan-only instance: the Khronos validation layer only when `validation` (the
    /// render backend's `ContextOptions::validation`), and no shader debug info.
    pub fn instance(validation: bool) -> wgpu::Instance {
        let mut d = wgpu::InstanceDescriptor::new_without_display_handle();
        d.backends = wgpu::Backends::VULKAN;
        d.flags = if validation {
            wgpu::InstanceFlags::VALIDATION
        } else {
            wgpu::InstanceFlags::empty()
        };
        wgpu::Instance::new(d)
    }
}

struct Tex {
    texture: wgpu::Texture,
    view: wgpu::TextureView,
    width: u32,
    height: u32,
}

fn make_tex(device: &wgpu::Device, w: u32, h: u32, usage: wgpu::TextureUsages, label: &str) -> Tex {
    let texture = device.create_texture(&wgpu::TextureDescriptor {
        label: Some(label),
        size: wgpu::Extent3d {
            width: w,
            height: h,
            depth_or_array_layers: 1,
        },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: VIEW_FORMAT,
        usage,
        view_formats: &[],
    });
    let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
    Tex {
        texture,
        view,
        width: w,
        height: h,
    }
}

pub struct Presenter {
    module: wgpu::ShaderModule,
    layout: wgpu::PipelineLayout,
    bgl: wgpu::BindGroupLayout,
    sampler: wgpu::Sampler,
    /// (target format, exact) → pipeline.
    pipelines: Vec<(wgpu::TextureFormat, bool, wgpu::RenderPipeline)>,
    frame: Option<Tex>,
    view: Option<Tex>,
}

impl Presenter {
    pub fn new(device: &wgpu::Device) -> Presenter {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("view blit"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("view blit"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 1,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("view blit"),
            bind_group_layouts: &[Some(&bgl)],
            immediate_size: 0,
        });
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("view blit"),
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            ..Default::default()
        });
        Presenter {
            module,
            layout,
            bgl,
            sampler,
            pipelines: Vec::new(),
            frame: None,
            view: None,
        }
    }

    fn pipeline(
        &mut self,
        device: &wgpu::Device,
        format: wgpu::TextureFormat,
        exact: bool,
    ) -> usize {
        if let Some(i) = self
            .pipelines
            .iter()
            .position(|(f, e, _)| *f == format && *e == exact)
        {
            return i;
        }
        let p = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("view blit"),
            layout: Some(&self.layout),
            vertex: wgpu::VertexState {
                module: &self.module,
                entry_point: Some("vs"),
                compilation_options: Default::default(),
                buffers: &[],
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: None,
            multisample: wgpu::MultisampleState::default(),
            fragment: Some(wgpu::FragmentState {
                module: &self.module,
                entry_point: Some(if exact { "fs_load" } else { "fs_sample" }),
                compilation_options: Default::default(),
                targets: &[Some(wgpu::ColorTargetState {
                    format,
                    blend: None,
                    write_mask: wgpu::ColorWrites::ALL,
                })],
            }),
            multiview_mask: None,
            cache: None,
        });
        self.pipelines.push((format, exact, p));
        self.pipelines.len() - 1
    }

    /// Uploads a frame's 8-bit RGBA and draws it into the view texture of `size` (created or
    /// resized as needed): texel for texel when the sizes match, bilinear otherwise.
    pub fn show(&mut self, gpu: &Gpu, rgba8: &[u8], w: u32, h: u32, size: (u32, u32)) {
        let device = &gpu.device;
        if self
            .frame
            .as_ref()
            .is_none_or(|t| (t.width, t.height) != (w, h))
        {
            self.frame = Some(make_tex(
                device,
                w,
                h,
                wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                "view frame",
            ));
        }
        if self
            .view
            .as_ref()
            .is_none_or(|t| (t.width, t.height) != size)
        {
            self.view = Some(make_tex(
                device,
                size.0,
                size.1,
                wgpu::TextureUsages::TEXTURE_BINDING
                    | wgpu::TextureUsages::RENDER_ATTACHMENT
                    | wgpu::TextureUsages::COPY_SRC,
                "view target",
            ));
        }
        let frame = self.frame.as_ref().expect("made above");
        gpu.queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture: &frame.texture,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            rgba8,
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(4 * w),
                rows_per_image: Some(h),
            },
            wgpu::Extent3d {
                width: w,
                height: h,
                depth_or_array_layers: 1,
            },
        );
        let exact = (w, h) == size;
        let pi = self.pipeline(device, VIEW_FORMAT, exact);
        let frame = self.frame.as_ref().expect("made above");
        let bind = self.bind(device, &frame.view);
        let target = &self.view.as_ref().expect("made above").view;
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("view"),
        });
        blit(&mut enc, target, &self.pipelines[pi].2, &bind, None);
        gpu.queue.submit([enc.finish()]);
    }

    fn bind(&self, device: &wgpu::Device, src: &wgpu::TextureView) -> wgpu::BindGroup {
        device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("view blit"),
            layout: &self.bgl,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::TextureView(src),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::Sampler(&self.sampler),
                },
            ],
        })
    }

    /// Encodes the view texture drawn into the rectangle `area` (x, y, width, height in
    /// pixels) of `target` (a surface of `format`), as large as fits at its aspect ratio,
    /// centred; the rest of `target` is cleared to black.
    pub fn draw_to(
        &mut self,
        device: &wgpu::Device,
        enc: &mut wgpu::CommandEncoder,
        target: &wgpu::TextureView,
        format: wgpu::TextureFormat,
        area: [f32; 4],
    ) {
        let Some((view, w, h)) = self
            .view
            .as_ref()
            .map(|t| (t.view.clone(), t.width, t.height))
        else {
            return;
        };
        let scale = (area[2] / w as f32).min(area[3] / h as f32);
        let (vw, vh) = (w as f32 * scale, h as f32 * scale);
        let vp = [
            area[0] + 0.5 * (area[2] - vw),
            area[1] + 0.5 * (area[3] - vh),
            vw,
            vh,
        ];
        let pi = self.pipeline(device, format, false);
        let bind = self.bind(device, &view);
        blit(enc, target, &self.pipelines[pi].2, &bind, Some(vp));
    }

    /// The view texture's pixels (8-bit RGBA, rows from the top), read back from the device.
    pub fn read_view(&self, gpu: &Gpu) -> Result<(u32, u32, Vec<u8>), ViewError> {
        let t = self
            .view
            .as_ref()
            .ok_or_else(|| ViewError::Wgpu("no frame shown yet".into()))?;
        let (w, h) = (t.width, t.height);
        let row = 4 * w;
        let padded =
            row.div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let buf = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("view readback"),
            size: padded as u64 * h as u64,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("readback"),
            });
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: &t.texture,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &buf,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(padded),
                    rows_per_image: Some(h),
                },
            },
            wgpu::Extent3d {
                width: w,
                height: h,
                depth_or_array_layers: 1,
            },
        );
        gpu.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        buf.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        gpu.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| ViewError::Wgpu(format!("readback: {e}")))?;
        rx.recv()
            .map_err(|_| ViewError::Wgpu("readback: no map result".into()))?
            .map_err(|e| ViewError::Wgpu(format!("readback: {e}")))?;
        let data = buf
            .slice(..)
            .get_mapped_range()
            .map_err(|e| ViewError::Wgpu(format!("readback: {e}")))?;
        let mut out = Vec::with_capacity((row * h) as usize);
        for y in 0..h as usize {
            out.extend_from_slice(&data[y * padded as usize..y * padded as usize + row as usize]);
        }
        drop(data);
        buf.unmap();
        Ok((w, h, out))
    }
}

fn blit(
    enc: &mut wgpu::CommandEncoder,
    target: &wgpu::TextureView,
    p: &wgpu::RenderPipeline,
    bind: &wgpu::BindGroup,
    viewport: Option<[f32; 4]>,
) {
    let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
        label: Some("view blit"),
        color_attachments: &[Some(wgpu::RenderPassColorAttachment {
            view: target,
            depth_slice: None,
            resolve_target: None,
            ops: wgpu::Operations {
                load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                store: wgpu::StoreOp::Store,
            },
        })],
        depth_stencil_attachment: None,
        timestamp_writes: None,
        occlusion_query_set: None,
        multiview_mask: None,
    });
    if let Some([x, y, w, h]) = viewport {
        if w >= 1.0 && h >= 1.0 {
            pass.set_viewport(x, y, w, h, 0.0, 1.0);
        }
    }
    pass.set_pipeline(p);
    pass.set_bind_group(0, bind, &[]);
    pass.draw(0..3, 0..1);
}
