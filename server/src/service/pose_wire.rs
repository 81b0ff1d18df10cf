//! StreamPose on the wire: every subscriber sends a pose's bytes as they were
//! encoded once, instead of cloning and encoding the pose for each of them.
//!
//! Why: at 1 kHz with 16 subscribers, cloning the `Pose` and running prost
//! over it per subscriber was about a seventh of bellowsd's samples
//! (`perf record` during `bellows-bench stream`), and that work grows with
//! the subscribers while the pose is the same for all of them. A
//! `StreamPoseResponse` is, on the wire, field 1 (the pose, length-delimited)
//! and field 3 (`missed`, a varint), so the response is written as those two
//! fields around the shared bytes; a test checks that prost decodes it to
//! the message the generated code would have sent.
//!
//! tonic's generated server fixes the codec of every method, so
//! [`JointServer`] answers `/bellows.v1.JointService/StreamPose` itself,
//! through tonic's own `Grpc::server_streaming` with [`WireCodec`], and
//! hands every other method to the generated `JointServiceServer`. The
//! generated trait's `stream_pose` still works (in-process callers get
//! decoded messages from the same stream code).

use std::convert::Infallible;
use std::sync::Arc;
use std::task::{Context, Poll};

use bellows_proto::v1 as pb;
use bellows_proto::v1::joint_service_server::JointServiceServer;
use tonic::Status;
use tonic::body::Body;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::codegen::{BoxFuture, http};
use tonic::server::NamedService;

use super::joint::JointApi;
use crate::joint::SharedPose;

/// The messages a pose stream is made of: built from a shared pose, or a gap.
pub trait PoseMessage: Send + 'static {
    /// `pose`, with the poses missed since the previous message.
    fn pose(pose: &Arc<SharedPose>, missed: u64) -> Self;
    /// The news that sequences `first..=last` will never come.
    fn gap(first: u64, last: u64, reason: &str, missed: u64) -> Self;
}

impl PoseMessage for pb::StreamPoseResponse {
    fn pose(pose: &Arc<SharedPose>, missed: u64) -> Self {
        pb::StreamPoseResponse { event: Some(pb::stream_pose_response::Event::Pose(pose.pose().clone())), missed }
    }

    fn gap(first: u64, last: u64, reason: &str, missed: u64) -> Self {
        pb::StreamPoseResponse {
            event: Some(pb::stream_pose_response::Event::Gap(pb::Gap {
                first_sequence: first,
                last_sequence: last,
                reason: reason.to_string(),
            })),
            missed,
        }
    }
}

/// A `StreamPoseResponse` as it goes on the wire.
#[derive(Debug)]
pub enum WireResponse {
    /// A pose, written from its shared encoding.
    Pose {
        /// The pose.
        pose: Arc<SharedPose>,
        /// Poses missed since the previous message.
        missed: u64,
    },
    /// Anything else (gaps, which are rare), encoded as usual.
    Message(Box<pb::StreamPoseResponse>),
}

impl PoseMessage for WireResponse {
    fn pose(pose: &Arc<SharedPose>, missed: u64) -> Self {
        WireResponse::Pose { pose: Arc::clone(pose), missed }
    }

    fn gap(first: u64, last: u64, reason: &str, missed: u64) -> Self {
        WireResponse::Message(Box::new(<pb::StreamPoseResponse as PoseMessage>::gap(first, last, reason, missed)))
    }
}

/// Field 1 (`pose`), length-delimited.
const POSE_KEY: u8 = (1 << 3) | 2;
/// Field 3 (`missed`), varint.
const MISSED_KEY: u8 = 3 << 3;

impl WireResponse {
    /// Writes the response's protobuf encoding to `dst`.
    fn encode_to(&self, dst: &mut impl prost::bytes::BufMut) -> Result<(), prost::EncodeError> {
        match self {
            WireResponse::Pose { pose, missed } => {
                let body = pose.encoded();
                dst.put_u8(POSE_KEY);
                prost::encoding::encode_varint(body.len() as u64, dst);
                dst.put_slice(body);
                if *missed != 0 {
                    dst.put_u8(MISSED_KEY);
                    prost::encoding::encode_varint(*missed, dst);
                }
                Ok(())
            }
            WireResponse::Message(m) => prost::Message::encode(m.as_ref(), dst),
        }
    }
}

/// StreamPose's codec: [`WireResponse`] out, `StreamPoseRequest` in (by prost).
#[derive(Debug, Default, Clone, Copy)]
pub struct WireCodec;

/// Writes [`WireResponse`]s.
#[derive(Debug, Default, Clone, Copy)]
pub struct WireEncoder;

impl Encoder for WireEncoder {
    type Item = WireResponse;
    type Error = Status;

    fn encode(&mut self, item: WireResponse, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        item.encode_to(dst).map_err(|e| Status::internal(format!("encoding a pose: {e}")))
    }
}

impl Codec for WireCodec {
    type Encode = WireResponse;
    type Decode = pb::StreamPoseRequest;
    type Encoder = WireEncoder;
    type Decoder = RequestDecoder;

    fn encoder(&mut self) -> WireEncoder {
        WireEncoder
    }

    fn decoder(&mut self) -> RequestDecoder {
        RequestDecoder(tonic_prost::ProstDecoder::default())
    }
}

/// Reads `StreamPoseRequest`s with prost.
#[derive(Debug, Default)]
pub struct RequestDecoder(tonic_prost::ProstDecoder<pb::StreamPoseRequest>);

impl Decoder for RequestDecoder {
    type Item = pb::StreamPoseRequest;
    type Error = Status;

    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<pb::StreamPoseRequest>, Status> {
        self.0.decode(src)
    }
}

/// The full path of StreamPose.
pub const STREAM_POSE_PATH: &str = "/bellows.v1.JointService/StreamPose";

/// `bellows.v1.JointService`: StreamPose from shared encodings, the rest by
/// the generated server.
#[derive(Clone)]
pub struct JointServer {
    api: JointApi,
    generated: JointServiceServer<JointApi>,
}

impl JointServer {
    /// Serves `api`.
    pub fn new(api: JointApi) -> Self {
        JointServer { generated: JointServiceServer::new(api.clone()), api }
    }
}

impl NamedService for JointServer {
    const NAME: &'static str = <JointServiceServer<JointApi> as NamedService>::NAME;
}

/// StreamPose as tonic's server-streaming handler.
struct StreamPose(JointApi);

impl tonic::server::ServerStreamingService<pb::StreamPoseRequest> for StreamPose {
    type Response = WireResponse;
    type ResponseStream = super::joint::PoseStream<WireResponse>;
    type Future = BoxFuture<tonic::Response<Self::ResponseStream>, Status>;

    fn call(&mut self, request: tonic::Request<pb::StreamPoseRequest>) -> Self::Future {
        let api = self.0.clone();
        Box::pin(async move { api.open_pose_stream::<WireResponse>(request).await })
    }
}

impl tower_service::Service<http::Request<Body>> for JointServer {
    type Response = http::Response<Body>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, req: http::Request<Body>) -> Self::Future {
        if req.uri().path() == STREAM_POSE_PATH {
            let api = self.api.clone();
            Box::pin(async move { Ok(tonic::server::Grpc::new(WireCodec).server_streaming(StreamPose(api), req).await) })
        } else {
            self.generated.call(req)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(sequence: u64) -> Arc<SharedPose> {
        let bend = Some(pb::Bend { u_rad: 0.1, v_rad: -0.2, theta_rad: 0.22, phi_rad: 0.4 });
        Arc::new(SharedPose::new(pb::Pose {
            sequence,
            epoch: 1_765_000_000_000_000,
            inductance_h: vec![1.21e-5, 1.3e-5, 1.19e-5, 1.25e-5],
            proximal: bend,
            distal: bend,
            overall: bend,
            orientation: Some(pb::Quaternion { x: 0.1, y: 0.1, z: 0.0, w: 0.99 }),
            calibration: 0,
            quality: Some(pb::PoseQuality { channel_flags: vec![pb::ChannelFlags::default(); 4], ..Default::default() }),
            ..Default::default()
        }))
    }

    fn decoded(w: &WireResponse) -> pb::StreamPoseResponse {
        let mut buf = Vec::new();
        w.encode_to(&mut buf).expect("a Vec grows as needed");
        prost::Message::decode(buf.as_slice()).expect("the wire form decodes")
    }

    #[test]
    fn the_wire_form_decodes_to_the_message_the_generated_code_sends() {
        for missed in [0, 1, 300, u64::MAX] {
            let p = pose(42);
            let expected = <pb::StreamPoseResponse as PoseMessage>::pose(&p, missed);
            let wire = <WireResponse as PoseMessage>::pose(&p, missed);
            assert_eq!(decoded(&wire), expected, "missed = {missed}");
            // And byte for byte what prost writes for the decoded message.
            let mut a = Vec::new();
            wire.encode_to(&mut a).expect("Vec");
            assert_eq!(a, prost::Message::encode_to_vec(&expected), "missed = {missed}");
        }
        let gap = <WireResponse as PoseMessage>::gap(5, 9, "device reconnected", 2);
        assert_eq!(decoded(&gap), <pb::StreamPoseResponse as PoseMessage>::gap(5, 9, "device reconnected", 2));
    }
}
