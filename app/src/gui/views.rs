//! Camera images on screen: one texture per camera, uploaded only when a new frame arrives, and
//! the scene view with the arms and their targets drawn over it.

use std::collections::HashMap;
use std::sync::Arc;

use eframe::egui::{
    self, Color32, ColorImage, Pos2, Rect, Stroke, TextureHandle, TextureOptions, Vec2,
};
use rig::{ArmSide, CameraFrame, FramePixels};

/// The textures of the live cameras, keyed by camera name.
#[derive(Default)]
pub struct CameraTextures {
    textures: HashMap<String, (usize, TextureHandle)>,
    /// Texture uploads so far (a frame counts once however often it is drawn).
    pub uploads: u64,
}

impl CameraTextures {
    /// The texture showing `frame`, uploading it only if it is not the frame shown last.
    pub fn texture(
        &mut self,
        ctx: &egui::Context,
        key: &str,
        frame: &Arc<CameraFrame>,
    ) -> Option<TextureHandle> {
        let identity = Arc::as_ptr(frame) as usize;
        if let Some((shown, texture)) = self.textures.get(key)
            && *shown == identity
        {
            return Some(texture.clone());
        }
        let image = color_image(frame)?;
        self.uploads += 1;
        let texture = match self.textures.remove(key) {
            Some((_, mut texture)) => {
                texture.set(image, TextureOptions::LINEAR);
                texture
            }
            None => ctx.load_texture(key, image, TextureOptions::LINEAR),
        };
        self.textures
            .insert(key.to_string(), (identity, texture.clone()));
        Some(texture)
    }
}

/// The frame as an egui image; JPEG frames are decoded.
pub fn color_image(frame: &CameraFrame) -> Option<ColorImage> {
    let size = [frame.width as usize, frame.height as usize];
    match &frame.pixels {
        FramePixels::Rgb8(rgb) if rgb.len() == size[0] * size[1] * 3 => {
            Some(ColorImage::from_rgb(size, rgb))
        }
        FramePixels::Rgb8(_) => None,
        FramePixels::Jpeg(jpeg) => {
            let mut decoder = jpeg_decoder::Decoder::new(jpeg.as_slice());
            let pixels = decoder.decode().ok()?;
            let info = decoder.info()?;
            let size = [info.width as usize, info.height as usize];
            match info.pixel_format {
                jpeg_decoder::PixelFormat::RGB24 => Some(ColorImage::from_rgb(size, &pixels)),
                jpeg_decoder::PixelFormat::L8 => Some(ColorImage::from_gray(size, &pixels)),
                _ => None,
            }
        }
    }
}

/// Colour of an arm in every overlay.
pub fn arm_color(side: ArmSide) -> Color32 {
    match side {
        ArmSide::Left => Color32::from_rgb(80, 170, 255),
        ArmSide::Right => Color32::from_rgb(255, 150, 60),
    }
}

/// Shows a camera image fitted into `size`, keeping its aspect ratio, with a caption. Returns the
/// rectangle the image took and the scale from image pixels to points.
pub fn show_image(
    ui: &mut egui::Ui,
    texture: &TextureHandle,
    size: Vec2,
    caption: &str,
) -> (Rect, f32) {
    let image_size = texture.size_vec2();
    let scale = (size.x / image_size.x).min(size.y / image_size.y).max(0.01);
    let shown = image_size * scale;
    let response = ui.add(egui::Image::new((texture.id(), shown)));
    let rect = response.rect;
    ui.painter().text(
        rect.left_top() + Vec2::new(4.0, 4.0),
        egui::Align2::LEFT_TOP,
        caption,
        egui::FontId::proportional(13.0),
        Color32::WHITE,
    );
    (rect, scale)
}

/// A placeholder of `size` saying why there is no image yet.
pub fn no_image(ui: &mut egui::Ui, size: Vec2, why: &str) {
    let (rect, _) = ui.allocate_exact_size(size, egui::Sense::hover());
    ui.painter().rect_filled(rect, 4.0, Color32::from_gray(30));
    ui.painter().text(
        rect.center(),
        egui::Align2::CENTER_CENTER,
        why,
        egui::FontId::proportional(14.0),
        Color32::GRAY,
    );
}

/// Draws the arms (filled), their commanded targets (rings) and the policy's predicted chunk
/// (a fading path of dots, nearest first) over the scene view.
pub fn draw_arms(
    painter: &egui::Painter,
    image_rect: Rect,
    scale: f32,
    snapshot: &super::service::Snapshot,
) {
    let at = |p: &[f32; 2]| {
        Pos2::new(
            image_rect.left() + p[0] * scale,
            image_rect.top() + p[1] * scale,
        )
    };
    for (side, points) in &snapshot.chunk_in_scene {
        let path: Vec<Pos2> = points.iter().map(at).collect();
        let color = arm_color(*side).gamma_multiply(0.6);
        painter.add(egui::Shape::line(path.clone(), Stroke::new(1.5, color)));
        for (k, p) in path.iter().enumerate() {
            let fade = 1.0 - k as f32 / path.len().max(1) as f32 * 0.7;
            painter.circle_filled(*p, 2.5, color.gamma_multiply(fade));
        }
    }
    for (side, p) in &snapshot.targets_in_scene {
        painter.circle_stroke(at(p), 7.0, Stroke::new(2.0, arm_color(*side)));
    }
    for (side, p) in &snapshot.arms_in_scene {
        painter.circle_filled(at(p), 4.0, arm_color(*side));
    }
}

/// A one-line text field with its label before it, named by the label for screen readers.
pub fn text_field(ui: &mut egui::Ui, label: &str, text: &mut String) -> egui::Response {
    ui.horizontal(|ui| {
        let label = ui.label(label);
        ui.text_edit_singleline(text).labelled_by(label.id)
    })
    .inner
}
